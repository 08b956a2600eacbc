"""tools/walkstats.py: per-walk statistics on synthetic walks with known answers, and refusals.

Fast (well under a second): pure numpy on short synthetic walks.  The comparison with the
recorded walks is in tests/test_walkers_like_people.py.
"""

from __future__ import annotations

import math
import pickle

import numpy as np
import pytest

from tools.walkstats import (
    WalkStatsError,
    clean_samples,
    count_turn_backs,
    summarise,
    walk_statistics,
)


def polyline_walk(
    points: list[tuple[float, float]], speed_mps: float = 0.5, rate_hz: float = 20.0
) -> tuple[np.ndarray, np.ndarray]:
    """Constant speed along the polyline (sharp corners), sampled at rate_hz."""
    p = np.asarray(points, dtype=np.float64)
    seg = np.linalg.norm(np.diff(p, axis=0), axis=1)
    s_knots = np.concatenate([[0.0], np.cumsum(seg)])
    t = np.arange(0.0, s_knots[-1] / speed_mps + 1e-9, 1.0 / rate_hz)
    s = t * speed_mps
    xy = np.column_stack([np.interp(s, s_knots, p[:, 0]), np.interp(s, s_knots, p[:, 1])])
    return t, xy


def test_straight_constant_speed_walk() -> None:
    t, xy = polyline_walk([(0.0, 0.0), (5.0, 0.0)])
    s = walk_statistics(t, xy)
    assert s.speed_median_mps == pytest.approx(0.5, abs=1e-9)
    assert s.speed_p90_mps == pytest.approx(0.5, abs=1e-9)
    assert s.speed_cv == pytest.approx(0.0, abs=1e-9)
    assert s.stopped_frac == 0.0
    assert s.heading_rate_median_dps == pytest.approx(0.0, abs=1e-9)
    assert s.heading_rate_p90_dps == pytest.approx(0.0, abs=1e-9)
    assert s.max_lateral_m == pytest.approx(0.0, abs=1e-12)
    assert s.max_lateral_frac == pytest.approx(0.0, abs=1e-12)
    assert s.max_lateral_speed_mps == pytest.approx(0.0, abs=1e-12)
    assert s.departure_ratio == pytest.approx(0.0, abs=1e-12)
    assert s.turn_backs == 0
    assert s.chord_m == pytest.approx(5.0)
    assert s.path_m == pytest.approx(5.0)
    assert s.duration_s == pytest.approx(10.0)


def test_straight_walk_diagonal_and_at_2p5_hz_gives_the_same() -> None:
    """The frame and the sampling rate do not matter for a straight constant-speed walk."""
    t, xy = polyline_walk([(1.0, -1.0), (4.0, 3.0)], speed_mps=0.8, rate_hz=2.5)
    s = walk_statistics(t, xy)
    assert s.speed_median_mps == pytest.approx(0.8, abs=1e-9)
    assert s.heading_rate_p90_dps == pytest.approx(0.0, abs=1e-6)
    assert s.max_lateral_m == pytest.approx(0.0, abs=1e-9)


def test_right_angle_walk() -> None:
    """3 m east, then 3 m north: the corner is 3/sqrt(2) m off the chord; the turn is 90 deg."""
    t, xy = polyline_walk([(0.0, 0.0), (3.0, 0.0), (3.0, 3.0)])
    s = walk_statistics(t, xy)
    assert s.max_lateral_m == pytest.approx(3.0 / math.sqrt(2.0), abs=1e-9)
    assert s.max_lateral_frac == pytest.approx(0.5, abs=1e-9)
    # walking east or north at 0.5 m/s, the part across the chord is 0.5 / sqrt(2)
    assert s.max_lateral_speed_mps == pytest.approx(0.5 / math.sqrt(2.0), abs=1e-6)
    assert s.turn_backs == 0  # 90 deg is not a reversal
    assert s.heading_rate_median_dps == pytest.approx(0.0, abs=1e-6)  # straight most of the time
    assert s.heading_rate_p90_dps > 0.0  # the turn is 1 s of the 11 s smoothed track
    assert s.speed_median_mps == pytest.approx(0.5, abs=1e-6)  # the corner slows the centroid
    assert s.speed_cv > 0.0


def test_heading_rates_add_up_to_the_turn() -> None:
    from tools.walkstats import clean_samples, heading_rates_dps, resample, smooth, velocity

    t, xy = polyline_walk([(0.0, 0.0), (3.0, 0.0), (3.0, 3.0)])
    tr, xr = resample(*clean_samples(t, xy))
    ts, xs = smooth(tr, xr)
    rates = heading_rates_dps(ts, velocity(ts, xs))
    assert float(np.sum(rates) * 0.1) == pytest.approx(90.0, abs=1.0)
    # ... and all of it within the 1 s smoothing window round the corner (t = 6 s)
    mid = 0.5 * (ts[1:] + ts[:-1])
    assert np.all(np.abs(mid[rates > 1e-6] - 6.0) <= 0.6)
    assert float(rates.max()) > 90.0  # faster than 90 deg/s at the middle of the turn


def test_a_stop_in_the_middle() -> None:
    """2 m, 4 s standing, 2 m: the 1 s smoothing blurs 0.2 s off each end of the stand."""
    t1, xy1 = polyline_walk([(0.0, 0.0), (2.0, 0.0)])
    t2, xy2 = polyline_walk([(2.0, 0.0), (4.0, 0.0)])
    tw = np.arange(0.05, 4.0, 0.05)
    t = np.concatenate([t1, t1[-1] + tw, t1[-1] + 4.0 + t2])
    # standing: a 1 mm postural sway (identical samples would be dropped as repeats)
    stand = np.column_stack([2.0 + 0.001 * np.sin(tw), np.zeros_like(tw)])
    xy = np.vstack([xy1, stand, xy2])
    s = walk_statistics(t, xy)
    # walking span: the smoothed track runs 0.5 .. 11.5 s; below 0.15 m/s for 4 - 2 * 0.2 s
    assert s.stopped_frac == pytest.approx(3.6 / 11.0, abs=0.02)
    assert s.speed_median_mps == pytest.approx(0.5, abs=1e-6)
    assert s.turn_backs == 0
    assert s.max_lateral_m == pytest.approx(0.0, abs=0.002)


def test_standing_before_and_after_is_not_a_stop() -> None:
    t, xy = polyline_walk([(0.0, 0.0), (3.0, 0.0)])
    tw = np.arange(0.05, 3.0, 0.05)
    jig = 0.001 * np.column_stack([np.sin(3 * tw), np.cos(3 * tw)])
    t_all = np.concatenate([t, t[-1] + tw])
    xy_all = np.vstack([xy, xy[-1] + jig])
    t_all = np.concatenate([tw - tw[-1] - 0.05, t_all])
    xy_all = np.vstack([xy[0] + jig, xy_all])
    assert walk_statistics(t_all, xy_all).stopped_frac == 0.0


def test_turn_back() -> None:
    t, xy = polyline_walk([(0.0, 0.0), (3.0, 0.0), (0.2, 0.0)])
    s = walk_statistics(t, xy)
    assert s.turn_backs == 1
    assert math.isnan(s.max_lateral_m) and math.isnan(s.max_lateral_speed_mps)  # chord < 1 m
    # there and back twice: two reversals
    t, xy = polyline_walk([(0.0, 0.0), (3.0, 0.0), (0.0, 0.0), (3.0, 0.1)])
    assert walk_statistics(t, xy).turn_backs == 2


def test_turn_back_after_a_stop_counts_and_a_slow_circle_does_not() -> None:
    # reversal with a stand between (turning on the spot): headings while standing are skipped
    vel = np.array([[0.5, 0.0]] * 20 + [[0.0, 0.0]] * 30 + [[-0.5, 0.0]] * 20)
    t = np.arange(len(vel)) * 0.1
    assert count_turn_backs(t, vel) == 1
    # a circle at 10 deg/s: 135 deg takes 13.5 s > the 5 s window
    th = np.radians(10.0 * np.arange(0.0, 40.0, 0.1))
    vel = 0.5 * np.column_stack([np.cos(th), np.sin(th)])
    assert count_turn_backs(np.arange(th.size) * 0.1, vel) == 0


def test_logger_repeats_are_not_read_as_stops() -> None:
    """Every other sample repeated (new time, same position): the statistics do not change."""
    t, xy = polyline_walk([(0.0, 0.0), (3.0, 0.0), (3.0, 2.0)], rate_hz=16.0)
    t_rep = np.sort(np.concatenate([t, t[::2][:-1] + 1.0 / 32.0]))
    xy_rep = np.column_stack([np.interp(t_rep, t, xy[:, i]) for i in range(2)])
    rep = np.isin(t_rep, t[::2][:-1] + 1.0 / 32.0)
    xy_rep[rep] = xy[::2][:-1]  # the repeat carries the previous position
    a, b = walk_statistics(t, xy), walk_statistics(t_rep, xy_rep)
    assert b.stopped_frac == 0.0
    for k, v in a.as_dict().items():
        assert b.as_dict()[k] == pytest.approx(v, rel=1e-9, abs=1e-12), k
    tc, _ = clean_samples(t_rep, xy_rep)
    assert tc.size == t.size


@pytest.mark.parametrize(
    "t, xy, message",
    [
        ([0.0, 1.0, math.nan, 3.0], [[0, 0], [1, 0], [2, 0], [3, 0]], "non-finite"),
        ([0.0, 1.0, 2.0, 3.0], [[0, 0], [1, math.nan], [2, 0], [3, 0]], "non-finite"),
        ([0.0, 1.0, 2.0, 3.0], [[0, 0], [1, math.inf], [2, 0], [3, 0]], "non-finite"),
        ([0.0], [[0.0, 0.0]], "at least 3 samples"),
        ([], np.zeros((0, 2)), "at least 3 samples"),
        ([0.0, 1.0, 0.5, 3.0], [[0, 0], [1, 0], [2, 0], [3, 0]], "time goes backwards"),
        ([0.0, 1.0, 1.0, 3.0], [[0, 0], [1, 0], [2, 0], [3, 0]], "two different positions"),
        ([0.0, 1.0, 2.0, 3.0], [[0, 0], [0, 0], [0, 0], [0, 0]], "too short"),
        ([0.0, 0.5, 1.0, 1.5], [[0, 0], [1, 0], [2, 0], [3, 0]], "too short"),
        ([0.0, 1.0, 2.0], [[0, 0, 0], [1, 0, 0], [2, 0, 0]], "need t_s"),
        ([[0.0, 1.0, 2.0]], [[0, 0], [1, 0], [2, 0]], "need t_s"),
    ],
)
def test_garbage_is_refused_with_a_clear_message(t, xy, message) -> None:  # type: ignore[no-untyped-def]
    with pytest.raises(WalkStatsError, match=message):
        walk_statistics(np.asarray(t, dtype=float), np.asarray(xy, dtype=float))
    assert issubclass(WalkStatsError, ValueError)


def test_summarise_skips_nan() -> None:
    a = walk_statistics(*polyline_walk([(0.0, 0.0), (4.0, 0.0)]))
    b = walk_statistics(*polyline_walk([(0.0, 0.0), (3.0, 0.0), (0.0, 0.1)]))  # no lateral
    s = summarise([a, b])
    assert s["max_lateral_m"] == (0.0, 0.0)
    assert s["turn_backs"] == (0.5, 0.9)


def test_study_pickle_reader_refuses_anything_but_arrays(tmp_path) -> None:  # type: ignore[no-untyped-def]
    from tools.walkstats_cli import read_study_pickle

    class Evil:
        def __reduce__(self):  # type: ignore[no-untyped-def]
            return (print, ("never",))

    bad = tmp_path / "evil.pkl"
    bad.write_bytes(pickle.dumps([[{"time": 0.0, "human_position": Evil()}]], protocol=2))
    with pytest.raises(ValueError, match="refusing to load .*print"):
        read_study_pickle(bad)
    # the real layout, written here: two segments, the second's clock restarting at 0
    seg1 = [{"time": 1.3 + 0.1 * k, "human_position": np.array([0.1 * k, 0.0, 1.7]),
             "robot_position": np.zeros(3)} for k in range(30)]  # fmt: skip
    seg2 = [{"time": 0.02 + 0.1 * k, "human_position": np.array([3.0, 0.1 * k, 1.7]),
             "robot_position": np.zeros(3)} for k in range(10)]  # fmt: skip
    good = tmp_path / "p9_nocoffee_adaptive_positions.pkl"
    good.write_bytes(pickle.dumps([seg1, seg2], protocol=4))  # 2 would need _codecs for bytes
    t, xy = read_study_pickle(good)
    assert t[0] == 0.0 and t.size == 40 and np.all(np.diff(t) > 0)
    assert t[30] == pytest.approx(3.0)  # one interval after segment 1's last sample (2.9 s)
    assert xy[35].tolist() == pytest.approx([3.0, 0.5])
    t1, _ = read_study_pickle(good, both_segments=False)
    assert t1.size == 30
    (tmp_path / "empty.pkl").write_bytes(pickle.dumps([], protocol=2))
    with pytest.raises(ValueError, match="list of segments"):
        read_study_pickle(tmp_path / "empty.pkl")
    (tmp_path / "junk.pkl").write_bytes(b"not a pickle")
    with pytest.raises(ValueError, match="not a paper-study positions pickle"):
        read_study_pickle(tmp_path / "junk.pkl")


def test_study_pickle_reader_on_a_published_file() -> None:
    from tools.walkstats_cli import DEFAULT_DATA, read_study_pickle

    f = DEFAULT_DATA / "paper_study_dev" / "nocoffee" / "p0_nocoffee_adaptive_positions.pkl"
    if not f.exists():
        pytest.skip("no ../shared/data")
    t, xy = read_study_pickle(f)
    assert t.size == 124 + 21 and np.all(np.diff(t) > 0)
    assert xy[0].tolist() == pytest.approx([1.63, -1.01], abs=0.01)  # the study's start
    assert xy[-1].tolist() == pytest.approx([-0.17, 2.68], abs=0.01)  # its goal
