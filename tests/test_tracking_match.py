"""companion.tracking: telemetry samples matched to the streamed reference (pure, no processes)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from companion.tracking import (
    REFUSE_REASONS,
    TRACKING_TOL_M,
    BootClock,
    ReferenceHistory,
    TrackingMatcher,
)

SPEED_MPS = 0.5  # the reference moves east at this speed
RATE_HZ = 50.0


def _ref(t_s: float) -> np.ndarray:
    return np.array([1.0 + SPEED_MPS * t_s, 2.0, 1.5])


def _streamed(t0_s: float = 100.0, n: int = 200, tracked: bool = True) -> ReferenceHistory:
    """A history as the streamer writes it: 50 Hz setpoints on the receiver's clock (t0_s on)."""
    h = ReferenceHistory()
    for k in range(n):
        t = t0_s + k / RATE_HZ
        h.append(t, _ref(t - t0_s), tracked)
    return h


def test_lagged_samples_are_compared_with_the_reference_at_their_sample_time():
    # the vehicle tracks the reference exactly; its samples arrive 15-45 ms late (transit, queues)
    t0 = 100.0
    m = TrackingMatcher(_streamed(t0))
    boot0_s = 7.0  # the autopilot's boot clock reads 7 s at our t0
    rng = np.random.default_rng(1)
    lags = np.concatenate([[0.015], rng.uniform(0.015, 0.045, 120)])  # the first is the fastest
    worst = 0.0
    for k, lag in enumerate(lags):
        t_true = t0 + 0.2 + k * 0.02
        boot_ms = round((boot0_s + t_true - t0) * 1e3)
        smp = m.match(boot_ms, t_true + lag, _ref(t_true - t0))
        assert smp is not None
        worst = max(worst, float(smp.error_m.max()))
        # its time on our clock: the true time plus only the smallest lag seen (15 ms), not its own
        assert abs(smp.t_s - (t_true + 0.015)) < 1.5e-3
    # 15 ms of constant lag at 0.5 m/s: 7.5 mm, far below the tolerance; the naive comparison
    # at arrival time would be off by up to 45 ms = 22.5 mm
    assert worst < 0.008
    assert worst < TRACKING_TOL_M / 4
    assert m.matched == len(lags) and sum(m.refused.values()) == 0


def test_interpolation_between_setpoints_and_hold_after_the_last():
    h = ReferenceHistory(max_gap_s=0.1)
    h.append(10.0, [0.0, 0.0, 1.0], True)
    h.append(10.02, [0.01, 0.0, 1.0], True)
    ref, why = h.at(10.01)
    assert why is None and ref is not None and np.allclose(ref, [0.005, 0.0, 1.0])
    ref, why = h.at(10.05)  # after the last setpoint: the vehicle holds on to it (for 0.1 s)
    assert why is None and ref is not None and np.allclose(ref, [0.01, 0.0, 1.0])
    assert h.at(10.2) == (None, "no_reference")
    assert h.at(9.99) == (None, "no_reference")


def test_missing_setpoints_and_untracked_phases_are_refused_with_their_reason():
    h = ReferenceHistory(max_gap_s=0.1)
    h.append(0.0, [0.0, 0.0, 1.0], False)  # the takeoff climb: not a mission setpoint
    h.append(0.02, [0.0, 0.0, 1.0], True)
    h.append(0.04, [0.0, 0.0, 1.0], True)
    h.append(0.5, [0.0, 0.0, 1.0], True)  # streaming paused for 0.46 s (link lost)
    m = TrackingMatcher(h)
    pos = [0.0, 0.0, 1.0]
    assert m.match(0, 0.0, pos) is None  # on the takeoff setpoint (sample time = arrival)
    assert m.match(10, 0.01, pos) is None  # between an untracked and a tracked setpoint
    assert m.match(30, 0.03, pos) is not None
    assert m.match(300, 0.3, pos) is None  # in the gap
    assert m.match(900, 0.9, pos) is None  # long after the last setpoint
    assert m.refused["untracked"] == 2
    assert m.refused["gap"] == 1
    assert m.refused["no_reference"] == 1
    assert m.matched == 1


def test_missing_telemetry_samples_do_not_shift_the_clock():
    # one sample in five arrives (the others were lost): each is still matched at its own time
    t0 = 50.0
    m = TrackingMatcher(_streamed(t0))
    for k in range(0, 150, 5):
        t_true = t0 + 0.1 + k * 0.02
        smp = m.match(round((t_true - t0) * 1e3), t_true + 0.002, _ref(t_true - t0))
        assert smp is not None and abs(smp.t_s - (t_true + 0.002)) < 1e-3
        assert float(smp.error_m.max()) < 0.002


@pytest.mark.parametrize(
    "pos",
    [
        [math.nan, 0.0, 1.0],
        [0.0, math.inf, 1.0],
        [0.0, 0.0, -math.inf],
    ],
)
def test_non_finite_positions_are_refused_and_counted(pos):
    m = TrackingMatcher(_streamed(0.0))
    assert m.match(100, 0.1, pos) is None
    assert m.refused == {**dict.fromkeys(REFUSE_REASONS, 0), "nonfinite": 1}
    assert m.matched == 0


def test_garbage_stamps_are_refused_and_counted():
    m = TrackingMatcher(_streamed(0.0))
    pos = _ref(0.1)
    assert m.match(-5, 0.1, pos) is None
    assert m.match(100, math.nan, pos) is None
    assert m.match(1.5, 0.1, pos) is None  # type: ignore[arg-type]  # not an integer stamp
    assert m.refused["bad_stamp"] == 3
    assert m.match(100, 0.1, pos) is not None  # and good samples still match afterwards


def test_garbage_position_shape_is_a_clear_error():
    m = TrackingMatcher(_streamed(0.0))
    with pytest.raises(ValueError):
        m.match(100, 0.1, [1.0, 2.0])


def test_autopilot_reboot_restarts_the_boot_clock():
    c = BootClock()
    assert c.sample_time(60_000, 1000.0) == pytest.approx(1000.0)
    assert c.sample_time(60_020, 1000.021) == pytest.approx(1000.02)
    # the autopilot restarted: its clock reads 0.5 s, arriving at our 1010 s
    assert c.sample_time(500, 1010.0) == pytest.approx(1010.0)
    assert c.reboots == 1
    assert c.sample_time(520, 1010.03) == pytest.approx(1010.02)


def test_a_boot_clock_that_stood_still_is_not_mapped_into_the_past():
    """The autopilot froze 3 s (its boot clock too) while the reference streamed on; after it, the
    vehicle is where the reference is *now*.  Mapped with the old offset its samples would land
    3 s in the past, 1.5 m behind on the reference: a false 'guarantee lost' (seen in a
    crash-restart test).  The late samples are refused until the clock is re-based."""
    t0 = 100.0
    m = TrackingMatcher(_streamed(t0, n=int(8 * RATE_HZ)))
    for k in range(50):  # 1 s on time, 5 ms transit
        t = t0 + k / RATE_HZ
        assert m.match(60_000 + 20 * k, t + 0.005, _ref(t - t0)) is not None
    errors, refused_before = [], m.refused["bad_stamp"]
    for k in range(100):  # resumed 3 s later: boot time goes on from where it stood
        t = t0 + 4.0 + k / RATE_HZ
        smp = m.match(61_000 + 20 * k, t + 0.005, _ref(t - t0))
        if smp is not None:
            errors.append(float(smp.error_m.max()))
    assert m.refused["bad_stamp"] - refused_before == m.clock.step_after - 1
    assert m.clock.steps == 1
    assert len(errors) == 100 - (m.clock.step_after - 1)
    assert max(errors) < 0.01  # against the reference it was flying, not one 3 s old
    with pytest.raises(ValueError):
        BootClock(max_lag_s=0.0)


def test_history_refuses_non_finite_setpoints_and_time_going_back():
    h = ReferenceHistory()
    with pytest.raises(ValueError, match="non-finite"):
        h.append(0.0, [math.nan, 0.0, 1.0], True)
    h.append(1.0, [0.0, 0.0, 1.0], True)
    with pytest.raises(ValueError, match="went back"):
        h.append(0.5, [0.0, 0.0, 1.0], True)
    assert len(h) == 1
    with pytest.raises(ValueError):
        BootClock(window=0)
