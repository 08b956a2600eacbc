"""The tracking certificate's tests on the SITL: inside E under the calibrated worst case, outside
it (and reported) under an overload.

References respect the planner's speed limit (each axis at most ``planner_speed_mps``), as the
planner's do.  Two kinds: random sequences (velocity switches at random times), and the
adversarial planner, which every control period moves the reference away from the vehicle on the
side the optimal disturbance pushes (together they are the game's optimal adversary).
"""

from __future__ import annotations

import random

import numpy as np
import pytest

from sitl import factory
from sitl.bench import random_reference_run
from sitl.disturbance import WorstCase, make_disturbance
from sitl.vehicle import SimVehicle


@pytest.fixture(scope="module")
def vc():
    return factory.load_vehicle_and_certificate()


def _sim(vc, disturbance: str, seed: int) -> SimVehicle:
    v, c = vc
    sim = SimVehicle(v, c, make_disturbance(disturbance, v), seed=seed, ground_z_m=None)
    sim.reset((0.0, 0.0, 1.0))
    return sim


def _adversarial_reference_run(sim: SimVehicle, duration_s: float, seed: int) -> None:
    """Reference velocity -speed * push_sign per axis, re-decided every control period, with
    random pauses so the vehicle is also caught while braking."""
    v = sim.vehicle
    adversary = WorstCase.for_vehicle(v)
    speed = v.planner_speed_mps
    rng = random.Random(seed)
    dt = 1.0 / sim.control_hz
    end = sim.t_s + duration_s
    while sim.t_s < end - 1e-9:
        p, vel, ref = sim.position_enu_m, sim.velocity_enu_mps, sim.reference_enu_m
        e = p - ref
        ref_v = [-speed * adversary.push_sign(i, float(e[i]), float(vel[i])) for i in range(3)]
        if rng.random() < 0.02:
            ref_v = [0.0, 0.0, 0.0]
        sim.set_reference(ref, ref_v)
        sim.advance_to(sim.t_s + dt)


@pytest.mark.parametrize("seed", range(6))
def test_worst_case_stays_inside_bound_random_references(vc, seed):
    sim = _sim(vc, "worst", seed)
    random_reference_run(sim, 20.0, vc[0].planner_speed_mps, seed, (0.05, 1.5))
    assert sim.bound_violations == 0, (sim.max_tracking_error_m, sim.bound_m)
    assert np.all(sim.max_tracking_error_m <= sim.bound_m)
    # The adversary makes the error substantial (a passive test would prove nothing).
    assert np.max(sim.max_tracking_error_m / sim.bound_m) > 0.3


@pytest.mark.parametrize("seed", range(3))
def test_worst_case_with_adversarial_planner_stays_inside_bound(vc, seed):
    sim = _sim(vc, "worst", seed)
    _adversarial_reference_run(sim, 20.0, seed)
    assert sim.bound_violations == 0, (sim.max_tracking_error_m, sim.bound_m)
    assert np.all(sim.max_tracking_error_m <= sim.bound_m)
    # The optimal adversary drives the error to the bound itself on every axis (it is tight).
    assert np.min(sim.max_tracking_error_m / sim.bound_m) > 0.9


def test_gusts_stay_inside_bound(vc):
    sim = _sim(vc, "gusts", 7)
    random_reference_run(sim, 20.0, vc[0].planner_speed_mps, 7, (0.05, 1.5))
    assert sim.bound_violations == 0
    assert np.all(sim.max_tracking_error_m <= sim.bound_m)


@pytest.mark.parametrize("factor", [3.0, 5.0])
def test_overload_leaves_the_bound_and_is_counted(vc, factor):
    sim = _sim(vc, f"overload:{factor}", 1)
    _adversarial_reference_run(sim, 10.0, 1)
    assert sim.bound_violations > 0
    assert np.any(sim.max_tracking_error_m > sim.bound_m)
    assert sim.within_bound() is False or sim.bound_violations > 0


def test_worst_case_inside_bound_at_the_minimum_physics_rate(vc):
    v, c = vc
    sim = SimVehicle(v, c, make_disturbance("worst", v), seed=4, physics_hz=200.0, ground_z_m=None)
    sim.reset((0.0, 0.0, 1.0))
    _adversarial_reference_run(sim, 10.0, 4)
    assert sim.bound_violations == 0
    assert np.all(sim.max_tracking_error_m <= sim.bound_m)
    assert np.min(sim.max_tracking_error_m / sim.bound_m) > 0.9
