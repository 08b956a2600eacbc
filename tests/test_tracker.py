"""The person tracker (companion/tracker.py): a constant-velocity Kalman filter (filterpy) with
repeat handling, outlier gating, dropouts, loss and re-initialisation, and refusal of garbage.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.tracker import PersonTracker, TrackerSettings

RATE_DT_S = 0.01  # 100 Hz, as the paper room's mocap
V_MPS = np.array([0.4, -0.2])  # a walking person (|v| = 0.45 m/s)
P0_M = np.array([-1.0, 1.5])


def truth(t_s: float) -> np.ndarray:
    return P0_M + V_MPS * t_s


def walk(
    tracker: PersonTracker, t0_s: float, t1_s: float, noise_m: float, seed: int = 0
) -> tuple[list[str], np.ndarray]:
    """Feed the constant-velocity walk's noisy samples in [t0_s, t1_s]; return the verdicts and
    the last raw sample."""
    rng = np.random.default_rng(seed)
    verdicts = []
    z = truth(t0_s)
    for n in range(round((t1_s - t0_s) / RATE_DT_S) + 1):
        t = t0_s + n * RATE_DT_S
        z = truth(t) + rng.normal(0.0, noise_m, 2)
        verdicts.append(tracker.update(t, z))
    return verdicts, z


def test_converges_to_a_constant_velocity_walk() -> None:
    tr = PersonTracker()
    verdicts, _ = walk(tr, 0.0, 3.0, noise_m=0.01)
    assert set(verdicts) == {"accepted"}
    assert tr.counts["accepted"] == 301
    pos, cov = tr.estimate(3.0)
    # 1 cm measurement noise at 100 Hz: after 3 s position within 1.5 cm; the velocity within
    # 3 of the filter's own velocity sigmas, which are below 10 cm/s (an agile-person model,
    # 3 m/s^2 white acceleration, trades velocity smoothing for not gating turns)
    assert np.linalg.norm(pos - truth(3.0)) < 0.015
    vel_std = np.sqrt(np.diag(np.asarray(tr.kf.P))[[1, 3]])
    assert np.all(vel_std < 0.1)
    assert np.all(np.abs(tr.velocity() - V_MPS) < 3 * vel_std)
    # and the filter's own uncertainty says so: position std below the measurement noise
    assert np.all(np.sqrt(np.diag(cov)) < 0.01)
    assert cov[0, 1] == pytest.approx(0.0, abs=1e-12)  # x and y are independent
    # prediction extrapolates the velocity: 1 s ahead within 3 of its own sigmas (and 30 cm)
    ahead, cov_ahead = tr.estimate(4.0)
    err = np.abs(ahead - truth(4.0))
    assert np.all(err < 3 * np.sqrt(np.diag(cov_ahead))) and np.all(err < 0.3)


def test_first_sample_starts_at_rest_with_wide_speed_uncertainty() -> None:
    tr = PersonTracker()
    assert tr.update(0.0, [0.5, 0.25]) == "accepted"
    pos, cov = tr.estimate(0.0)
    np.testing.assert_allclose(pos, [0.5, 0.25])
    np.testing.assert_allclose(tr.velocity(), [0.0, 0.0])
    # 1 s later the position's spread is dominated by the initial speed std (1 m/s)
    _, cov1 = tr.estimate(1.0)
    assert math.sqrt(cov1[0, 0]) > 0.9


def test_repeated_samples_are_not_read_as_a_stop() -> None:
    tr = PersonTracker()
    _, last = walk(tr, 0.0, 2.0, noise_m=0.002)
    v_before = tr.velocity().copy()
    # the mocap logger re-sends the last pose for 0.3 s (bitwise the same)
    verdicts = [tr.update(2.0 + n * RATE_DT_S, last) for n in range(1, 31)]
    assert verdicts == ["repeat"] * 30
    assert tr.counts["repeat"] == 30
    np.testing.assert_array_equal(tr.velocity(), v_before)  # untouched
    # the prediction keeps walking through the repeats: at 2.3 s it is 13.5 cm on, as the truth
    pos, _ = tr.estimate(2.3)
    assert np.linalg.norm(pos - truth(2.3)) < 0.02
    # the next real sample is accepted (not gated) and the velocity is still the walk's
    assert tr.update(2.31, truth(2.31)) == "accepted"
    assert np.all(np.abs(tr.velocity() - V_MPS) < 0.05)

    # contrast: a person who really stops (positions still jitter by 0.3 mm) is read as stopped
    stop = PersonTracker()
    _, last = walk(stop, 0.0, 2.0, noise_m=0.002)
    rng = np.random.default_rng(5)
    for n in range(1, 101):
        assert stop.update(2.0 + n * RATE_DT_S, last + rng.normal(0.0, 3e-4, 2)) == "accepted"
    assert np.linalg.norm(stop.velocity()) < 0.1


def test_an_outlier_ten_metres_away_is_rejected_and_counted() -> None:
    tr = PersonTracker()
    walk(tr, 0.0, 2.0, noise_m=0.002)
    pos_before, _ = tr.estimate(2.0)
    v_before = tr.velocity().copy()
    assert tr.update(2.01, truth(2.01) + [10.0, 0.0]) == "too_fast"  # 10 m in 10 ms
    assert tr.counts["too_fast"] == 1
    np.testing.assert_array_equal(tr.velocity(), v_before)
    pos_after, _ = tr.estimate(2.0)
    np.testing.assert_array_equal(pos_after, pos_before)
    assert tr.update(2.02, truth(2.02)) == "accepted"
    assert tr.counts == {"accepted": 202, "repeat": 0, "gated": 0, "too_fast": 1, "reinit": 0}


def test_a_plausible_jump_outside_the_chi2_gate_is_gated() -> None:
    tr = PersonTracker()
    walk(tr, 0.0, 2.0, noise_m=0.002)
    # 12 cm in 10 ms is within what a person could do by the speed check (3 m/s + 10 cm) but
    # far outside the filter's innovation covariance (a few mm): the chi^2 gate rejects it
    _, cov = tr.estimate(2.01)
    s_xx = cov[0, 0] + tr.settings.meas_std_m**2
    assert 0.12**2 / s_xx > tr.settings.gate_chi2
    assert tr.update(2.01, truth(2.01) + [0.12, 0.0]) == "gated"
    assert tr.counts["gated"] == 1
    assert tr.update(2.02, truth(2.02)) == "accepted"
    pos, _ = tr.estimate(2.02)
    assert np.linalg.norm(pos - truth(2.02)) < 0.01  # the outlier did not pull the estimate


def test_a_dropout_widens_the_covariance_monotonically() -> None:
    tr = PersonTracker()
    walk(tr, 0.0, 2.0, noise_m=0.002)
    traces = [float(np.trace(tr.estimate(2.0 + dt)[1])) for dt in np.arange(0.0, 1.01, 0.05)]
    assert all(b > a for a, b in zip(traces, traces[1:], strict=False))
    assert traces[-1] > 100 * traces[0]
    # after a 1 s dropout the position is uncertain by more than 10 cm per axis (a person can
    # change her speed in a second), where it was a few millimetres
    _, cov = tr.estimate(3.0)
    assert np.all(np.sqrt(np.diag(cov)) > 0.1)
    assert np.all(np.sqrt(np.diag(tr.estimate(2.0)[1])) < 0.01)
    # estimate() does not change the filter's state
    assert tr.t_s == pytest.approx(2.0)
    # after the dropout a sample on the walk is accepted (the wide prediction still gates it in)
    assert not tr.lost(2.9)
    assert tr.update(2.9, truth(2.9)) == "accepted"


def test_lost_after_lost_after_s_then_restarts_on_the_next_sample() -> None:
    tr = PersonTracker(TrackerSettings(lost_after_s=1.0))
    assert tr.lost(0.0)  # never seen
    walk(tr, 0.0, 2.0, noise_m=0.002)
    assert not tr.lost(2.0)
    assert not tr.lost(3.0)  # exactly lost_after_s: not yet
    assert tr.lost(3.001)
    # she reappears 2 m away: a new track starts there, at rest
    assert tr.update(3.5, [0.5, 0.5]) == "accepted"
    assert not tr.lost(3.5)
    pos, _ = tr.estimate(3.5)
    np.testing.assert_allclose(pos, [0.5, 0.5])
    np.testing.assert_allclose(tr.velocity(), [0.0, 0.0])


def test_consistent_rejections_reinitialise_the_track() -> None:
    """The marker really moved (the mocap re-zeroed the body by 0.5 m): after reinit_after
    consecutive rejections the track restarts on the new samples."""
    s = TrackerSettings(reinit_after=8)
    tr = PersonTracker(s)
    walk(tr, 0.0, 2.0, noise_m=0.002)
    offset = np.array([0.0, 0.5])
    verdicts = [tr.update(2.0 + n * RATE_DT_S, truth(2.0 + n * RATE_DT_S) + offset)
                for n in range(1, 9)]  # fmt: skip
    assert verdicts == ["too_fast"] * 7 + ["reinit"]
    assert tr.counts["reinit"] == 1 and tr.counts["too_fast"] == 8
    pos, _ = tr.estimate(2.08)
    np.testing.assert_allclose(pos, truth(2.08) + offset, atol=1e-9)
    # the next samples on the new track are accepted, and the velocity is learnt again
    verdicts = [tr.update(2.08 + n * RATE_DT_S, truth(2.08 + n * RATE_DT_S) + offset)
                for n in range(1, 201)]  # fmt: skip
    assert set(verdicts) == {"accepted"}
    assert np.all(np.abs(tr.velocity() - V_MPS) < 0.02)


def test_a_rejection_streak_is_broken_by_a_good_sample() -> None:
    tr = PersonTracker(TrackerSettings(reinit_after=3))
    walk(tr, 0.0, 1.0, noise_m=0.002)
    for n in range(20):  # outlier, outlier, good, outlier, outlier, good, ...
        t = 1.0 + (n + 1) * RATE_DT_S
        z = truth(t) + ([5.0, 0.0] if n % 3 != 2 else [0.0, 0.0])
        assert tr.update(t, z) != "reinit"
    assert tr.counts["reinit"] == 0


def test_a_sample_older_than_the_filter_is_stale() -> None:
    tr = PersonTracker()
    walk(tr, 0.0, 1.0, noise_m=0.002)
    v = tr.velocity().copy()
    assert tr.update(0.5, [0.0, 0.0]) == "stale"
    np.testing.assert_array_equal(tr.velocity(), v)


@pytest.mark.parametrize(
    ("t_s", "xy"),
    [
        (0.1, [math.nan, 0.0]),
        (0.1, [0.0, math.inf]),
        (math.nan, [0.0, 0.0]),
        (math.inf, [0.0, 0.0]),
    ],
)
def test_garbage_is_refused_and_leaves_the_state_alone(t_s: float, xy: list[float]) -> None:
    tr = PersonTracker()
    tr.update(0.0, [0.0, 0.0])
    before = dict(tr.counts)
    with pytest.raises(ValueError, match="finite"):
        tr.update(t_s, np.array(xy))
    assert tr.counts == before
    assert tr.update(0.01, [0.001, 0.0]) == "accepted"  # and it goes on working


def test_wrong_shape_and_unseen_person_are_clear_errors() -> None:
    tr = PersonTracker()
    with pytest.raises(ValueError, match="no person"):
        tr.estimate(0.0)
    with pytest.raises(ValueError):
        tr.update(0.0, np.array([1.0, 2.0, 3.0]))
    np.testing.assert_array_equal(tr.velocity(), [0.0, 0.0])


@pytest.mark.parametrize(
    "change",
    [
        {"meas_std_m": 0.0},
        {"accel_var_m2ps4": -1.0},
        {"gate_chi2": math.nan},
        {"lost_after_s": math.inf},
        {"max_speed_mps": 0.0},
    ],
)
def test_bad_settings_are_clear_errors(change: dict[str, float]) -> None:
    with pytest.raises(ValueError, match="must be positive"):
        TrackerSettings(**change)  # type: ignore[arg-type]


def _turn_walk(speed_mps: float, turn_s: float, rate_dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """West at speed_mps for 2 s, then a 90 degree turn to the north over turn_s (a constant
    turn rate), then north for 2 s: a person stepping round a spill."""
    t = np.arange(0.0, 4.0 + turn_s, rate_dt_s)
    heading = np.pi - np.clip((t - 2.0) / turn_s, 0.0, 1.0) * (np.pi / 2)  # west -> north
    v = speed_mps * np.column_stack([np.cos(heading), np.sin(heading)])
    xy = np.vstack([[0.0, 0.0], np.cumsum(v[:-1] * rate_dt_s, axis=0)])
    return t, xy


def test_a_person_turning_round_a_spill_is_tracked_not_gated() -> None:
    # 1 m/s, a right angle in 0.3 s (a centripetal acceleration of about 5 m/s^2), 10 Hz as
    # the paper study's logger: every sample is hers and none may be refused
    t, xy = _turn_walk(1.0, 0.3, 0.1)
    tr = PersonTracker()
    verdicts = [tr.update(float(a), b) for a, b in zip(t, xy, strict=True)]
    assert verdicts.count("accepted") == len(t)
    pos, _ = tr.estimate(float(t[-1]))
    assert np.linalg.norm(pos - xy[-1]) < 0.02
    # the filter of the first version (1 (m/s^2)^2) refused the turn: one refused sample let
    # the prediction run on along the old heading, so the next ones were refused too, until the
    # track restarted 0.8 s later
    old = PersonTracker(TrackerSettings(accel_var_m2ps4=1.0))
    old_verdicts = [old.update(float(a), b) for a, b in zip(t, xy, strict=True)]
    assert old_verdicts.count("gated") >= 5 and old_verdicts.count("reinit") == 1


def test_the_paper_studys_coffee_walks_are_tracked_without_refusals(shared_data) -> None:
    from tools.walkio import load_walk

    refused = 0
    for f in sorted((shared_data / "paper_study_dev" / "coffee").glob("*_positions.pkl")):
        w = load_walk(f)
        tr = PersonTracker()
        for a, b in zip(w.t_s, w.xy_m, strict=True):
            tr.update(float(a), b)
        refused += tr.counts["gated"] + tr.counts["too_fast"]
        assert tr.counts["reinit"] == 0, f.name
    # one: a 14 cm jump in 0.1 s in p3_coffee_irrational at 8.9 s, just after she had slowed to
    # 0.15 m/s (the mocap's, not hers); the first version refused 26 of these 2132 samples and
    # restarted 3 tracks
    assert refused <= 1


@pytest.mark.parametrize("dt_s", [0.0, 1e-3, 0.02, 0.0667, 0.4, 2.5])
@pytest.mark.parametrize("var", [1.0, 9.0])
def test_process_noise_is_filterpys_discrete_white_noise(dt_s: float, var: float) -> None:
    """The tracker's Q, written out (filterpy's goes through scipy's block_diag, 0.8 ms a call),
    is filterpy's own, bit for bit (so flights are unchanged), for the intervals streams have."""
    from filterpy.common import Q_discrete_white_noise

    from companion.tracker import process_noise

    want = Q_discrete_white_noise(dim=2, dt=dt_s, var=var, block_size=2, order_by_dim=True)
    got = process_noise(dt_s, var)
    assert got.shape == (4, 4)
    assert np.array_equal(got, want)
    if dt_s > 0:  # and it is not all zeros: the position variance grows as var dt^4 / 4
        assert got[0, 0] == pytest.approx(var * dt_s**4 / 4) and got[3, 3] == pytest.approx(
            var * dt_s**2
        )
