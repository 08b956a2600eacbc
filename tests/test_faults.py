"""Faults in the loop (tools/faults.py, the pipeline's reactions, ``wary eval``'s fault flags).

First each fault model as a pure function (rates, burst lengths, the delay distribution, the noise
sigma measured from a sample, swaps, overrun draws), then the pipeline's reactions without
dynamics (tracking escapes, late plans), then each fault in a closed-loop flight across a
crossing person (tests/test_eval.py's walk): the violation count and the reaction, with the
reaction switched off where that shows it is what keeps her safe.  Garbage flags last.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.errors import InputError
from companion.pipeline import Pipeline, PipelineSettings, hold_plan, land_plan, splice_plans
from companion.planner import PAPER_ROBOT_GOAL_ENU_M, PAPER_ROBOT_START_ENU_M, PAPER_ROOM
from companion.scenario import load_scenario
from tools import walkgen
from tools.cli import main as wary_main
from tools.evaluate import EvalSettings, run_one
from tools.faults import FaultSettings, deliver_poses, dropout_bursts, plan_latency_s

RATE_HZ = 20.0


def stream(duration_s: float, rate_hz: float = RATE_HZ) -> tuple[np.ndarray, np.ndarray]:
    """A person walking east at 0.5 m/s, sampled at rate_hz."""
    t = np.arange(0.0, duration_s, 1.0 / rate_hz)
    return t, np.column_stack([0.5 * t, np.zeros_like(t)])


def rng(seed: int = 3) -> np.random.Generator:
    return np.random.default_rng(seed)


# -- the pure fault models ----------------------------------------------------------------------


def test_no_faults_deliver_the_true_stream_on_time() -> None:
    t, xy = stream(10.0)
    out = deliver_poses(FaultSettings(), t, xy, rng())
    np.testing.assert_array_equal(out.arrival_s, t)
    np.testing.assert_array_equal(out.stamp_s, t)
    np.testing.assert_array_equal(out.xy_m, xy)
    assert out.dropped == 0 and out.swapped == 0 and not out.bursts_s and not out.swaps_s
    assert not FaultSettings().any_pose_fault and FaultSettings().describe() == "none"


def test_random_dropouts_at_their_rate() -> None:
    t, xy = stream(1000.0)  # 20 000 samples
    out = deliver_poses(FaultSettings(drop_prob=0.2), t, xy, rng())
    frac = out.dropped / t.size
    assert abs(frac - 0.2) < 4 * math.sqrt(0.2 * 0.8 / t.size)  # 4 sigma: 0.0113
    # the delivered ones are unchanged, on time, in order
    keep = np.isin(t, out.stamp_s)
    np.testing.assert_array_equal(out.xy_m, xy[keep])
    np.testing.assert_array_equal(out.arrival_s, out.stamp_s)


def test_dropout_bursts_last_at_most_their_bound_and_drop_every_sample_inside() -> None:
    fs = FaultSettings(burst_rate_hz=0.5, burst_max_s=2.0)
    bursts = dropout_bursts(fs, rng(), 0.0, 2000.0)
    n = len(bursts)
    assert abs(n - 1000) < 4 * math.sqrt(1000)  # Poisson(1000)
    lengths = np.array([b[1] for b in bursts])
    assert lengths.min() > 0 and lengths.max() <= 2.0
    assert lengths.mean() == pytest.approx(1.0, abs=0.05)  # U(0, 2]: mean 1, se 0.018
    # in a stream: a fixed 2 s burst at 3 s drops exactly the samples in [3, 5)
    t, xy = stream(10.0)
    out = deliver_poses(FaultSettings(burst_at_s=(3.0,), burst_max_s=2.0), t, xy, rng())
    assert out.bursts_s == ((3.0, 2.0),)
    lost = t[(t >= 3.0) & (t < 5.0)]
    assert out.dropped == lost.size == 40
    assert not np.any(np.isin(lost, out.stamp_s))
    assert float(np.max(np.diff(out.stamp_s))) == pytest.approx(2.0 + 1 / RATE_HZ)


def test_latency_and_jitter_delay_within_their_bounds_with_capture_stamps() -> None:
    t, xy = stream(500.0)  # 10 000 samples
    fs = FaultSettings(latency_s=0.1, jitter_s=0.2)
    out = deliver_poses(fs, t, xy, rng())
    delay = out.arrival_s - out.stamp_s
    assert delay.min() >= 0.1 and delay.max() <= 0.3
    assert delay.mean() == pytest.approx(0.2, abs=0.005)  # U[0.1, 0.3]: se 0.0006
    assert delay.std() == pytest.approx(0.2 / math.sqrt(12), rel=0.05)
    assert np.all(np.diff(out.arrival_s) >= 0)  # delivered in arrival order
    assert np.any(np.diff(out.stamp_s) < 0)  # a jitter of 4 sample intervals reorders them
    np.testing.assert_array_equal(np.sort(out.stamp_s), t)  # the true capture stamps, all kept
    # a bridge that stamps on receipt: the stamp is the arrival time
    late = deliver_poses(FaultSettings(latency_s=0.5, stamp="arrival"), t, xy, rng())
    np.testing.assert_allclose(late.stamp_s, t + 0.5)
    np.testing.assert_array_equal(late.xy_m, xy)


def test_mocap_noise_has_the_requested_sigma() -> None:
    t, xy = stream(1000.0)
    out = deliver_poses(FaultSettings(noise_sigma_m=0.03), t, xy, rng())
    err = out.xy_m - xy
    assert err.std(axis=0) == pytest.approx([0.03, 0.03], rel=0.03)  # se of a std: 0.5 %
    assert np.all(np.abs(err.mean(axis=0)) < 4 * 0.03 / math.sqrt(t.size))


def test_an_identity_swap_puts_her_at_a_wrong_position_for_its_duration() -> None:
    t, xy = stream(10.0)
    out = deliver_poses(FaultSettings(swap_at_s=(2.0,), swap_s=0.5, swap_m=1.5), t, xy, rng())
    inside = (t >= 2.0) & (t < 2.5)
    off = np.hypot(*(out.xy_m - xy).T)
    np.testing.assert_allclose(off[inside], 1.5)
    assert np.all(off[~inside] == 0.0)
    assert out.swapped == 10 and out.swaps_s == ((2.0, 0.5),)
    # one direction per swap (another person walking beside her)
    d = out.xy_m[inside] - xy[inside]
    np.testing.assert_allclose(d, np.repeat(d[:1], len(d), axis=0))
    # random swaps at their rate
    t, xy = stream(2000.0)
    many = deliver_poses(FaultSettings(swap_rate_hz=0.2, swap_s=0.25), t, xy, rng())
    assert abs(len(many.swaps_s) - 400) < 4 * math.sqrt(400)


def test_planner_overruns_at_their_probability() -> None:
    r = rng()
    draws = np.array([plan_latency_s(FaultSettings(overrun_s=0.3, overrun_prob=0.25), r)
                      for _ in range(4000)])  # fmt: skip
    assert set(np.unique(draws)) == {0.0, 0.3}
    assert abs(np.mean(draws > 0) - 0.25) < 4 * math.sqrt(0.25 * 0.75 / 4000)
    assert plan_latency_s(FaultSettings(), r) == 0.0


@pytest.mark.parametrize(
    ("kw", "needle"),
    [
        ({"drop_prob": 1.5}, "probability"),
        ({"drop_prob": -0.1}, "must be >= 0"),
        ({"latency_s": math.nan}, "finite"),
        ({"jitter_s": True}, "finite number"),
        ({"stamp": "gps"}, "capture, arrival"),
        ({"burst_at_s": (1.0,), "burst_max_s": 0.0}, "burst_max_s must be > 0"),
        ({"swap_at_s": (1.0, -2.0)}, "must be >= 0"),
        ({"overrun_prob": 2.0}, "probability"),
    ],
)
def test_bad_fault_settings_are_refused(kw: dict[str, object], needle: str) -> None:
    with pytest.raises(InputError, match=needle):
        FaultSettings(**kw)  # type: ignore[arg-type]


# -- the pipeline's reactions, without dynamics -------------------------------------------------

BOUND_M = np.array([0.1, 0.1, 0.05])
START = np.array(PAPER_ROBOT_START_ENU_M)
GOAL = np.array(PAPER_ROBOT_GOAL_ENU_M)


def make(**kw: object) -> Pipeline:
    return Pipeline(PipelineSettings(**kw), PAPER_ROOM, [(-0.17, 2.60)], BOUND_M, START, GOAL)  # type: ignore[arg-type]


def test_a_tracking_error_outside_the_box_widens_it_then_lands() -> None:
    core = make()
    core.step(0.0)
    ref, _ = core.setpoint(0.0)
    # inside the box (and within the tolerance): nothing
    assert core.observe_tracking(0.0, ref + [0.1, -0.1, 0.05], ref) is None
    assert core.guarantee_holds and core.reactions["tracking_escapes"] == 0
    # 0.16 m on x: the guarantee is gone; the box becomes 1.25 x the error, and it replans
    assert core.observe_tracking(0.02, ref + [0.16, 0.0, 0.0], ref) == "widen"
    assert not core.guarantee_holds
    assert core.reactions["tracking_escapes"] == 1 and core.reactions["widenings"] == 1
    np.testing.assert_allclose(core.effective_bound_m, [0.2, 0.1, 0.05])
    np.testing.assert_allclose(core.planner.bound_m, [0.2, 0.1, 0.05])
    assert core.step(0.02)  # replanned at once with the wider box
    # still outside E but inside the widened box: one escape, no new widening
    assert core.observe_tracking(0.04, ref + [0.18, 0.0, 0.0], ref) is None
    assert core.reactions["widenings"] == 1 and core.reactions["tracking_escapes"] == 1
    # beyond 3 x bound_m: land below, planned round people, then straight down
    assert core.observe_tracking(0.06, ref + [0.31, 0.0, 0.0], ref) == "land"
    assert core.reactions["landings"] == 1 and core.landing_since_s == pytest.approx(0.06)
    assert core.goal_enu_m is not None
    assert core.goal_enu_m[2] == pytest.approx(PAPER_ROOM.z_min_m + 0.05, abs=1e-5)
    core.set_goal(GOAL)  # ignored once landing
    assert core.goal_enu_m[2] < 0.1


def test_the_last_bit_of_a_landing_goes_straight_down_at_the_planner_speed() -> None:
    plan = land_plan(np.array([0.5, 0.2, 1.5]), 10.0, 0.25, 0.0)
    assert plan.kind == "land"
    np.testing.assert_allclose(plan.times_s, [10.0, 16.0])  # 1.5 m at 0.25 m/s
    np.testing.assert_allclose(plan.sample(13.0)[0], [0.5, 0.2, 0.75])
    np.testing.assert_allclose(plan.sample(13.0)[1], [0.0, 0.0, -0.25])
    np.testing.assert_allclose(plan.sample(99.0)[0], [0.5, 0.2, 0.0])  # then stays on the floor
    on_floor = land_plan(np.array([0.5, 0.2, 0.0]), 10.0, 0.25, 0.0)
    assert on_floor.times_s.size == 1 and on_floor.kind == "land"
    with pytest.raises(ValueError, match="landing speed"):
        land_plan(np.array([0.5, 0.2, 1.5]), 10.0, 0.0, 0.0)


@pytest.mark.parametrize("reaction", ["land", "none"])
def test_the_other_escape_reactions(reaction: str) -> None:
    core = make(escape_reaction=reaction)
    core.step(0.0)
    ref, _ = core.setpoint(0.0)
    out = core.observe_tracking(0.02, ref + [0.0, 0.15, 0.0], ref)
    assert not core.guarantee_holds and core.reactions["tracking_escapes"] == 1
    assert core.reactions["widenings"] == 0
    assert out == ("land" if reaction == "land" else "escape")
    assert core.reactions["landings"] == (1 if reaction == "land" else 0)


def test_a_widened_box_that_does_not_fit_the_room_lands() -> None:
    core = make()
    core.step(0.0)
    ref, _ = core.setpoint(0.0)
    # the goal y = -0.80 is 0.24 m from the wall y = -1.04: a 0.25 m box does not fit there
    assert core.observe_tracking(0.02, ref + [0.0, 0.2, 0.0], ref) == "land"
    assert core.reactions["widenings"] == 0 and core.reactions["landings"] == 1


def test_a_late_plan_planned_ahead_splices_without_a_jump() -> None:
    core = make()
    ref, vel = [], []
    for n in range(200):  # 4 s, every plan 0.3 s late (later than the 0.2 s period)
        t = 0.02 * n
        core.step(t, plan_latency_s=0.3)
        pos, v = core.setpoint(t, 0.02)
        ref.append(pos)
        vel.append(v)
    jumps = np.max(np.abs(np.diff(np.array(ref), axis=0)), axis=1)
    assert jumps.max() <= 0.25 * 0.02 + 1e-9  # never faster than the speed limit: no jump
    # and each setpoint's velocity takes the vehicle's reference to the next one: no jump as the
    # vehicle sees it at a spliced knot either (test_pipeline.py has one an ulp off the grid)
    seen = np.max(np.abs(np.diff(np.array(ref), axis=0) - 0.02 * np.array(vel[:-1])), axis=1)
    assert seen.max() < 1e-9
    r = core.reactions
    assert r["overruns"] >= 12 and r["replans_skipped"] >= 12
    assert r["late_plans_discarded"] == 1  # the first (not planned ahead: no latency seen yet)
    assert r["late_plans_adopted"] == core.plans >= 11
    assert ref[-1][1] < START[1] - 0.5  # it made progress towards the goal
    # splice: the current plan until the new one starts, then the new one
    cur = hold_plan(START, 0.0)
    new = hold_plan(START, 0.5)
    sp = splice_plans(cur, new, 0.2)
    assert sp.times_s[0] == pytest.approx(0.2) and sp.times_s[-1] == pytest.approx(0.5)
    assert splice_plans(cur, new, 0.6) is new


def test_a_widening_while_a_late_plan_is_pending_replans_once_it_is_in() -> None:
    """A replan asked for at once (next replan at -inf: a widening, a new goal) while the planner
    is busy with a late plan.  The busy loop used to add replan periods to -inf for ever (a
    Monte-Carlo run with --overrun-s hung on it); now the replan starts when the late plan is in."""
    core = make()
    core.step(0.0, plan_latency_s=0.3)
    assert core.pending is not None
    ref, _ = core.setpoint(0.02)
    assert core.observe_tracking(0.02, ref + [0.16, 0.0, 0.0], ref) == "widen"
    assert core.reactions["widenings"] == 1 and core.next_replan_s == -math.inf
    for n in range(2, 15):  # 0.04-0.28 s: busy, nothing adopted, the request kept
        assert core.step(0.02 * n, plan_latency_s=0.3) is False
    assert core.next_replan_s == -math.inf and core.pending is not None
    core.step(0.30, plan_latency_s=0.3)  # the late plan is in: the asked-for replan starts now
    assert core.pending is not None and core.pending[1] == pytest.approx(0.60)
    assert core.next_replan_s == pytest.approx(0.30 + core.settings.replan_period_s)


# -- each fault in a closed-loop flight ---------------------------------------------------------


@pytest.fixture(scope="module")
def paper_room():  # type: ignore[no-untyped-def]
    return load_scenario("paper-room")


@pytest.fixture(scope="module")
def crossing():  # type: ignore[no-untyped-def]
    """She walks east to west at y = 0.9 m and crosses the robot's line x = -0.27 at about
    6.0 s, when the robot (2.24 -> -0.80 at 0.25 m/s) is near there too (tests/test_eval.py).
    Seed 2: with the issue-13 walkers (more sway and wander, a slower start) seed 1's walk no
    longer brings the ghost-less drone into her under the identity swap below (0 violating
    steps at swap times 4.5-6 s); seed 2's does (31), as seed 1's did before."""
    return walkgen.straight((1.55, 0.9), (-1.9, 0.9), seed=2, speed_mps=0.35, dwell_goal_s=1.0)


def flight(paper_room, crossing, method: str = "infer", **kw: object) -> dict:  # type: ignore[no-untyped-def]
    return run_one(paper_room, crossing, method, EvalSettings(**kw))  # type: ignore[arg-type]


@pytest.mark.slow
def test_flight_without_faults_and_within_the_calibrated_wind_triggers_no_reaction(
    paper_room,
    crossing,  # type: ignore[no-untyped-def]
) -> None:
    res = flight(paper_room, crossing, disturbance="worst", extra_time_s=2.0)
    assert res["violations"] == 0
    assert res["guarantee_holds"] and res["true_bound_violation_steps"] == 0
    assert all(v == 0 for v in res["reactions"].values()), res["reactions"]
    assert res["effective_bound_m"] == res["bound_m"]
    # the adversary pushed the measured error to the edge of the box without leaving it
    assert res["max_observed_error_m"][0] > 0.9 * res["bound_m"][0]


@pytest.mark.slow
def test_flight_with_a_2_s_dropout_as_she_crosses(paper_room, crossing) -> None:  # type: ignore[no-untyped-def]
    fs = FaultSettings(burst_at_s=(4.0,), burst_max_s=2.0)
    res = flight(paper_room, crossing, faults=fs)
    assert res["poses_dropped"] == 40  # 2 s at 20 Hz
    assert res["violations"] == 0 and res["reached_goal"]
    # lost after 1 s: the keep-out widened to everywhere she could have walked (a few replans)
    assert res["reactions"]["lost_episodes"] == 1
    assert 3 <= res["reactions"]["lost_person_forecasts"] <= 6


@pytest.mark.slow
def test_flight_with_random_dropouts_latency_jitter_and_noise(paper_room, crossing) -> None:  # type: ignore[no-untyped-def]
    res = flight(paper_room, crossing, faults=FaultSettings(drop_prob=0.3))
    assert res["violations"] == 0 and res["reached_goal"]
    assert 0.2 < res["poses_dropped"] / (res["poses_dropped"] + res["poses_delivered"]) < 0.4
    assert res["reactions"]["lost_episodes"] == 0  # gaps of a few samples: the filter predicts
    late = flight(paper_room, crossing, faults=FaultSettings(latency_s=0.2, jitter_s=0.1))
    assert late["violations"] == 0 and late["reached_goal"]
    assert late["poses"].get("stale", 0) > 0  # reordered by the jitter: the older ones refused
    noisy = flight(paper_room, crossing, faults=FaultSettings(noise_sigma_m=0.03))
    assert noisy["violations"] == 0 and noisy["reached_goal"]
    assert noisy["poses"]["gated"] > 50  # 3 cm noise against the filter's 1 cm: often gated


@pytest.mark.slow
def test_flight_with_an_identity_swap_the_old_track_is_kept_as_a_ghost(
    paper_room,
    crossing,  # type: ignore[no-untyped-def]
) -> None:
    # seed 1's walk: with the agile tracker (9 (m/s^2)^2) seed 2's drone, boxed in by the
    # mass-1 cells of the swap, holds 5 cm short of where the old tracker's did and ends 18
    # steps inside her even with the ghost (31 without): the swap leaves no safe motion at all
    # there.  On seed 1's walk the ghost is what makes the difference (0 steps; 16 without)
    crossing = walkgen.straight((1.55, 0.9), (-1.9, 0.9), seed=1, speed_mps=0.35, dwell_goal_s=1.0)
    fs = FaultSettings(swap_at_s=(4.5,), swap_s=1.0, swap_m=1.5)
    res = flight(paper_room, crossing, faults=fs)
    assert res["poses_swapped"] == 20
    assert res["poses"]["reinit"] == 2  # onto the wrong position, and back
    assert res["reactions"]["reinit_ghosts"] == 2 and res["reactions"]["ghost_forecasts"] > 0
    assert res["violations"] == 0
    # without the ghost the tracker follows the wrong person and the drone flies into her
    # (the defaults' near-field alone also keeps her clear here: it is off in this comparison)
    bare_settings = PipelineSettings(reinit_ghost_s=0.0, nearfield_horizon_s=0.0)
    bare = flight(paper_room, crossing, faults=fs, pipeline=bare_settings)
    assert bare["violations"] > 10 and bare["reactions"]["reinit_ghosts"] == 0
    # a swap of a few samples is only gated (too fast to be her)
    short = flight(paper_room, crossing, faults=FaultSettings(swap_at_s=(4.5,), swap_s=0.25))
    assert short["poses"]["too_fast"] == 5 and "reinit" not in short["poses"]
    assert short["violations"] == 0


@pytest.mark.slow
def test_flight_in_wind_beyond_the_bound_widens_or_lands(paper_room, crossing) -> None:  # type: ignore[no-untyped-def]
    res = flight(paper_room, crossing, disturbance="overload:2", extra_time_s=2.0)
    bound = np.array(res["bound_m"])
    assert not res["guarantee_holds"] and res["true_bound_violation_steps"] > 0
    assert np.any(np.array(res["max_observed_error_m"]) > bound)  # seen from telemetry
    assert res["reactions"]["tracking_escapes"] >= 1 and res["reactions"]["widenings"] >= 1
    assert np.all(np.array(res["effective_bound_m"]) >= bound)
    assert np.any(np.array(res["effective_bound_m"]) > 1.2 * bound)
    assert res["violations"] == 0 and res["landing_at_s"] is None
    landed = flight(
        paper_room, crossing, disturbance="overload:2",
        pipeline=PipelineSettings(escape_reaction="land"),
    )  # fmt: skip
    assert landed["reactions"]["landings"] == 1 and landed["reactions"]["widenings"] == 0
    assert landed["landing_at_s"] is not None and landed["touchdown_s"] is not None
    assert landed["landing_at_s"] < landed["touchdown_s"] and not landed["reached_goal"]
    assert landed["violations"] == 0


@pytest.mark.slow
def test_flight_with_a_planner_that_overruns_every_period(paper_room, crossing) -> None:  # type: ignore[no-untyped-def]
    res = flight(paper_room, crossing, faults=FaultSettings(overrun_s=0.3))
    r = res["reactions"]
    assert r["overruns"] > 30 and r["replans_skipped"] > 30
    assert r["late_plans_adopted"] == res["plans"] > 30
    assert r["late_plans_discarded"] <= 2
    assert res["violations"] == 0 and res["reached_goal"]


def assert_inside_the_box(res: dict) -> None:  # type: ignore[type-arg]
    """No tracking escape: the observed error (telemetry vs the reference the vehicle tracked)
    and the simulator's own within E, the guarantee kept, no reaction to an escape."""
    bound = np.array(res["bound_m"])
    r = res["reactions"]
    assert r["tracking_escapes"] == 0 and r["widenings"] == 0 and r["landings"] == 0, r
    assert res["guarantee_holds"] and res["true_bound_violation_steps"] == 0
    observed = np.array(res["max_observed_error_m"])
    assert np.all(observed <= bound), (observed, bound)
    assert np.all(np.array(res["max_tracking_error_m"]) <= bound)
    assert res["effective_bound_m"] == res["bound_m"]


@pytest.mark.slow
def test_late_plans_under_the_worst_case_adversary_stay_in_the_box(paper_room, crossing) -> None:  # type: ignore[no-untyped-def]
    """Every plan 0.3 s late, spliced ahead, under the worst-case disturbance: before the
    setpoint's velocity was the mean over the control interval, a spliced knot an ulp after a
    control step made the vehicle's reference jump 5 mm and the error left E (2 escapes, 1.017 x
    the bound on this flight)."""
    res = flight(paper_room, crossing, disturbance="worst", extra_time_s=2.0,
                 faults=FaultSettings(overrun_s=0.3))  # fmt: skip
    assert res["reactions"]["late_plans_adopted"] > 30
    assert_inside_the_box(res)
    assert res["max_observed_error_m"][0] > 0.9 * res["bound_m"][0]  # pushed to the edge
    assert res["violations"] == 0


@pytest.mark.slow
@pytest.mark.parametrize("index", [94, 11])
def test_the_overrun_flights_that_left_the_box_stay_inside_it(index: int) -> None:
    """docs/faults.md's row "30 % of replans 0.5 s late" (seed 4, N = 100, the cautious preset):
    trials 94 and 11 are worst-case-adversary flights that left E by 3.5 % and 3.4 % (a 5 mm and
    a 10 mm reference jump at a spliced knot); replayed, they stay inside."""
    from tools.montecarlo_eval import replay

    es = EvalSettings(pipeline=PipelineSettings.cautious(),
                      faults=FaultSettings(overrun_s=0.5, overrun_prob=0.3))  # fmt: skip
    res = replay(4, index, load_scenario("paper-room"), record=False, settings=es)
    assert res["trial"]["disturbance"] == "worst"
    assert res["reactions"]["late_plans_adopted"] >= 3
    assert_inside_the_box(res)
    assert not res["tracking_escape"] and not res["violated"]
    assert res["tracking_ratio"] > 0.99  # the adversary still pushed to the edge of the box


# -- the flags ----------------------------------------------------------------------------------


def test_garbage_fault_flags_are_one_line_and_exit_2(capsys: pytest.CaptureFixture[str]) -> None:
    cases = [
        (["--drop-prob", "lots"], "--drop-prob 'lots': expected a number"),
        (["--drop-prob", "1.5"], "probability in [0, 1]"),
        (["--latency-s", "-1"], "--latency-s must be >= 0"),
        (["--jitter-s", "inf"], "finite"),
        (["--noise-sigma-m", "nan"], "finite"),
        (["--burst-at", "3,soon"], "--burst-at '3,soon'"),
        (["--burst-at", ","], "no times"),
        (["--swap-at", "1", "--swap-s", "0"], "--swap-s must be > 0"),
        (["--pose-stamp", "gps"], "capture, arrival"),
        (["--overrun-prob", "2"], "--overrun-prob is a probability"),
        (["--on-escape", "pray"], "must be one of widen, land, none, got 'pray'"),
        (["--reinit-ghost-s", "-1"], "reinit_ghost_s must be finite and >= 0"),
    ]
    for args, needle in cases:
        code = wary_main(["eval", "--quiet", "--walk", "generate:straight", *args])
        out, err = capsys.readouterr()
        lines = err.strip().splitlines()
        assert code == 2, (args, err)
        assert len(lines) == 1 and lines[0].startswith("wary eval: error: "), (args, err)
        assert needle in lines[0], (args, err)
        assert "Traceback" not in err and out == ""
