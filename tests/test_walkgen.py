"""Walk generators: human-like speed and sway, endpoints, room, determinism, environments."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from companion.grid import Room
from tools.walkgen import (
    DETOUR_DEVIATION_RANGE_M,
    KINDS,
    PAPER_GOAL_B_M,
    PAPER_GOAL_M,
    PAPER_ROOM,
    PAPER_START_M,
    detour,
    draw_style,
    generate,
    straight,
    triangle,
    turn_away,
    walk_stats,
    walkers,
)
from tools.walkio import load_walk

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
START, GOAL, GOAL_B = np.array(PAPER_START_M), np.array(PAPER_GOAL_M), np.array(PAPER_GOAL_B_M)


@pytest.fixture(scope="module")
def crowd() -> dict[str, list]:
    """16 walkers of each kind in the paper's room (the study's population)."""
    return {kind: walkers(kind, 16, seed0=0) for kind in KINDS}


def _lateral_m(xy: np.ndarray, a: np.ndarray, b: np.ndarray) -> np.ndarray:
    u = (b - a) / np.linalg.norm(b - a)
    return (xy - a) @ np.array([-u[1], u[0]])


def _in_room(xy: np.ndarray, room: Room = PAPER_ROOM) -> bool:
    return bool(
        np.all((xy[:, 0] >= room.x_min_m) & (xy[:, 0] <= room.x_max_m))
        and np.all((xy[:, 1] >= room.y_min_m) & (xy[:, 1] <= room.y_max_m))
    )


# ------------------------------------------------------------------------------ the walker model


def test_trip_speed_distribution():
    rng = np.random.default_rng(0)
    v = np.array([draw_style(rng).trip_speed_mps for _ in range(4000)])
    assert v.min() >= 0.35 and v.max() <= 0.50
    assert np.median(v) == pytest.approx(0.47, abs=0.005)


def test_straight_walkers_speed_band(crowd):
    stats = [walk_stats(w) for w in crowd["straight"]]
    trip = np.array([s["trip_speed_mps"] for s in stats])
    # measured on the walk itself, the same way as on recordings (tools.walkgen.walk_stats): the
    # path on a 0.4 s grid, sway included (1.5-7.5 cm at 0.5-0.7 Hz), so it reads up to ~5 %
    # above the drawn trip speed, which the generator solves for along the centreline
    assert trip.min() >= 0.34 and trip.max() <= 0.53
    assert 0.44 <= np.median(trip) <= 0.50
    cruise = np.array([s["median_mps"] for s in stats])
    # steady walking: moving speed ~ trip speed (within the 8-16 % speed fluctuation)
    assert np.all(np.abs(cruise - trip) < 0.05)
    assert np.all(cruise < 0.70)


def test_straight_endpoints_timing_and_shape():
    w = straight(START, GOAL, seed=3)
    assert w.t_s[0] == 0.0
    np.testing.assert_allclose(np.diff(w.t_s), 0.05, atol=1e-12)  # 20 Hz default
    np.testing.assert_array_equal(w.xy_m[0], START)
    assert np.linalg.norm(w.xy_m[-1] - GOAL) < 0.01  # stops at the goal (2 mm postural sway)
    v = np.linalg.norm(np.diff(w.xy_m, axis=0), axis=1) / 0.05
    assert v[0] < 0.05  # starts from rest
    assert v[-1] < 0.05  # ends at rest (dwelling)
    acc = np.abs(np.diff(v)) / 0.05
    # smooth: no jumps in speed.  Recorded walks (resampled to 10 Hz, repeats dropped) have
    # |d speed/dt| p95 of 0.8-2.7 m/s^2 (mocap noise and sway); the generated ones about 0.4
    assert acc.max() < 1.5
    # slows near the goal: the last 8 cm are walked slower than the cruise
    rem = np.linalg.norm(w.xy_m[1:] - GOAL, axis=1)
    assert v[(rem < 0.08) & (rem > 0.02)].max() < 0.8 * np.median(v[v > 0.1])
    lat = _lateral_m(w.xy_m, START, GOAL)
    assert 0.01 < np.abs(lat).max() < 0.3  # sway and wander (paper study nocoffee: 0.10-0.23 m)


def test_straight_options():
    w = straight(
        START, GOAL, seed=3, speed_mps=0.4, rate_hz=50.0, dwell_start_s=1.0, dwell_goal_s=0
    )
    np.testing.assert_allclose(np.diff(w.t_s), 0.02, atol=1e-12)
    assert walk_stats(w)["trip_speed_mps"] == pytest.approx(0.4, abs=0.025)  # sway: see above
    moved = np.linalg.norm(w.xy_m - START, axis=1) > 0.03
    assert w.t_s[np.argmax(moved)] > 1.0  # stood at the start for the first second
    assert np.linalg.norm(w.xy_m[-1] - GOAL) < 1e-3  # no dwell: ends on the goal


def test_determinism(crowd):
    a = straight(START, GOAL, seed=11)
    b = straight(START, GOAL, seed=11)
    c = straight(START, GOAL, seed=12)
    np.testing.assert_array_equal(a.xy_m, b.xy_m)
    np.testing.assert_array_equal(a.t_s, b.t_s)
    assert a.xy_m.shape != c.xy_m.shape or not np.array_equal(a.xy_m, c.xy_m)
    for kind in KINDS:
        again = walkers(kind, 4, seed0=0)
        for w1, w2 in zip(again, crowd[kind][:4], strict=True):  # the i-th is the same for any n
            np.testing.assert_array_equal(w1.xy_m, w2.xy_m)
            assert w1.person_id == w2.person_id
        durations = {round(w.duration_s, 3) for w in crowd[kind]}
        assert len(durations) > 8, "different walkers differ"
    other = walkers("straight", 4, seed0=1)
    assert not np.array_equal(other[0].xy_m, crowd["straight"][0].xy_m)


def test_every_walker_stays_in_the_room_without_repeats(crowd):
    for kind, ws in crowd.items():
        for w in ws:
            assert _in_room(w.xy_m), (kind, w.person_id)
            same = np.all(np.diff(w.xy_m, axis=0) == 0, axis=1)
            assert not same.any(), f"{kind} {w.person_id}: identical consecutive samples"
            np.testing.assert_array_equal(w.xy_m[0], START)


# ------------------------------------------------------------------------------ the environments


def test_detour_leaves_the_line_as_recorded_detours_do(crowd):
    lo, hi = DETOUR_DEVIATION_RANGE_M
    centre = 0.5 * (START + GOAL)  # generate()'s default spill: r = 0.25 m at the middle
    for w in crowd["detour"]:
        dev = np.abs(_lateral_m(w.xy_m, START, GOAL)).max()
        assert 0.7 <= dev <= 1.5, dev  # recorded detours: 0.7 to 1.5 m
        assert lo - 0.1 <= dev <= hi + 0.1
        assert np.linalg.norm(w.xy_m - centre, axis=1).min() > 0.25 + 0.2  # never steps in it
        assert np.linalg.norm(w.xy_m[-1] - GOAL) < 0.01
    # the side away from an off-centre obstacle, and both sides available on request
    c = centre + np.array([0.9, 0.44]) * 0.15  # 0.15 m to the right of the line
    w = detour(START, GOAL, c, 0.2, seed=1)
    assert _lateral_m(w.xy_m, START, GOAL).max() > 0.7  # went left (positive lateral)
    w2 = detour(START, GOAL, c, 0.2, seed=1, side="right", deviation_m=0.8)
    assert _lateral_m(w2.xy_m, START, GOAL).min() < -0.7
    assert np.linalg.norm(w2.xy_m - c, axis=1).min() > 0.2 + 0.25


def test_a_trip_speed_the_bends_cap_does_not_leave_her_crawling():
    """Monte-Carlo trial 102 of seed 0 (paper-room): the drawn 0.63 m/s is more than this
    detour's bends allow (about 0.52 m/s).  The cruise-speed secant used to step to its
    0.05 m/s floor there, and she walked 4 m in 75 s; now the closest reachable trip speed."""
    w = detour(
        (-0.97887, 1.60540), (1.01692, 0.17970), (0.04217, 0.84231), 0.25011,
        seed=2020827230, speed_mps=0.62810, dwell_goal_s=0.33,
    )  # fmt: skip
    trip = walk_stats(w)["trip_speed_mps"]
    assert 0.4 < trip < 0.63, trip
    assert w.duration_s < 15.0


def test_detour_errors():
    with pytest.raises(ValueError, match="does not block the straight walk"):
        detour(START, GOAL, (1.5, 2.5), 0.2, seed=0)
    with pytest.raises(ValueError, match="covers the start or the goal"):
        detour(START, GOAL, START + 0.1 * (GOAL - START) / 4, 0.3, seed=0)
    with pytest.raises(ValueError, match="no detour round the obstacle fits"):
        detour((1.5, -1.0), (1.5, 2.5), (1.5, 0.7), 0.3, seed=0, side="right", deviation_m=1.0)
    with pytest.raises(ValueError, match="side must be"):
        detour(START, GOAL, 0.5 * (START + GOAL), 0.25, seed=0, side="up")


def test_triangle_visits_both_goals_and_returns(crowd):
    for w in crowd["triangle"]:
        for g in (GOAL, GOAL_B):
            d = np.linalg.norm(w.xy_m - g, axis=1)
            assert d.min() < 0.01
            assert (d < 0.02).sum() * 0.05 >= 0.45  # pauses there (0.5-1.5 s)
        ia = np.argmin(np.linalg.norm(w.xy_m - GOAL, axis=1))
        ib = np.argmin(np.linalg.norm(w.xy_m - GOAL_B, axis=1))
        assert ia < ib  # a first, then b
        assert np.linalg.norm(w.xy_m[-1] - START) < 0.01  # back at the (unknown) start
        assert 20.0 < w.duration_s < 40.0  # about 10.9 m of walking at 0.35-0.5 m/s, with pauses
    w = triangle(START, GOAL, GOAL_B, seed=0, pause_s=2.0)
    d = np.linalg.norm(w.xy_m - GOAL_B, axis=1)
    assert (d < 0.02).sum() * 0.05 >= 1.95


@pytest.mark.parametrize("after_s", [2.0, 3.0, 4.0, 5.0])
def test_turn_away_back(after_s):
    u = (GOAL - START) / np.linalg.norm(GOAL - START)
    for seed in range(3):
        w = turn_away(START, GOAL, seed=seed, turn_after_s=after_s)
        # heading of the track smoothed over 1 s (21 samples): her progress, not her gait sway
        # (which swings the raw 20 Hz heading by up to 40 deg at a slow start)
        ker = np.ones(21) / 21
        sm = np.column_stack([np.convolve(w.xy_m[:, i], ker, mode="valid") for i in range(2)])
        t_sm = w.t_s[10:-10]
        v = np.diff(sm, axis=0)
        sp = np.linalg.norm(v, axis=1)
        cos = (v @ u) / np.maximum(sp, 1e-12)
        k = np.flatnonzero((cos < np.cos(np.radians(30))) & (sp / 0.05 > 0.1))[0]
        assert after_s - 0.3 <= t_sm[k] <= after_s + 1.2  # the heading leaves the goal line
        turning = (t_sm[:-1] >= t_sm[k]) & (t_sm[:-1] <= t_sm[k] + 1.0)
        assert (sp[turning] / 0.05).min() > 0.1  # turns while walking, without stopping
        assert np.linalg.norm(w.xy_m - GOAL, axis=1).min() > 1.0  # never reaches the goal
        assert np.linalg.norm(w.xy_m[-1] - START) < 0.01  # walked back to where she came from


def test_turn_away_sideways_and_errors():
    w = turn_away(START, GOAL, seed=0, turn="left", turn_after_s=3.0, away_m=1.2)
    u = (GOAL - START) / np.linalg.norm(GOAL - START)
    end = w.xy_m[-1] - START
    assert end @ u == pytest.approx(np.linalg.norm(w.xy_m[-1] - START) * 0.8, abs=0.6)
    assert _lateral_m(w.xy_m[-1:], START, GOAL)[0] == pytest.approx(1.2, abs=0.02)
    with pytest.raises(ValueError, match="outside the room"):
        turn_away(START, GOAL, seed=0, turn="right")
    with pytest.raises(ValueError, match="would reach the goal first"):
        turn_away(START, GOAL, seed=0, turn_after_s=12.0)
    with pytest.raises(ValueError, match="turn must be"):
        turn_away(START, GOAL, seed=0, turn="around")


def test_room_checks():
    with pytest.raises(ValueError, match=r"start \(2.500, 0.000\) m is outside the room"):
        straight((2.5, 0.0), GOAL, seed=0)
    with pytest.raises(ValueError, match="goal .* is outside the room"):
        straight(START, (0.0, 3.0), seed=0)
    with pytest.raises(ValueError, match="goal b .* outside"):
        triangle(START, GOAL, (-2.5, 0.0), seed=0)
    big = Room(-10.0, 10.0, -10.0, 10.0)
    w = straight((-8.0, -8.0), (8.0, 8.0), seed=0, room=big)
    assert np.linalg.norm(w.xy_m[-1] - (8.0, 8.0)) < 0.01
    with pytest.raises(ValueError, match="finite"):
        straight((float("nan"), 0.0), GOAL, seed=0)
    with pytest.raises(ValueError, match="rate_hz"):
        straight(START, GOAL, seed=0, rate_hz=0.0)
    with pytest.raises(TypeError, match="seed"):
        straight(START, GOAL, seed="one")  # type: ignore[arg-type]


def test_generate_specs():
    w = generate("detour:side=left,dev=1.0", seed=2)
    # the centreline's 1.0 m, plus or minus her wander (6-16 cm, squeezed near the ends)
    assert np.abs(_lateral_m(w.xy_m, START, GOAL)).max() == pytest.approx(1.0, abs=0.15)
    assert generate("turn_away:turn=left,after=3", seed=2).source == "walkgen:turn-away:left"
    assert walk_stats(generate("straight:speed=0.4", seed=2))["trip_speed_mps"] == pytest.approx(
        0.4, abs=0.025
    )
    for bad, match in [
        ("run", "unknown walk generator 'run'"),
        ("straight:dev=1", "unknown option.*dev for straight"),
        ("detour:dev", "not key=value"),
        ("detour:dev=wide", "dev='wide' is not a number"),
        ("straight:speed=-1", "positive"),
    ]:
        with pytest.raises(ValueError, match=match):
            generate(bad, seed=0)


# ------------------------------------------------------------------------------ against recordings


@pytest.mark.skipif(not DATA.is_dir(), reason=f"recorded walks not found at {DATA}")
def test_generated_walks_look_like_the_recorded_ones(crowd):
    diag = walk_stats(load_walk(DATA / "pilot_walks_same_room" / "sylvia_diagonal.bag"))
    right = walk_stats(load_walk(DATA / "pilot_walks_same_room" / "sylvia_right_angle.bag"))
    gen = [walk_stats(w) for w in crowd["straight"]]
    from tools.walkio import Walk
    from tools.walkstats_cli import read_study_pickle

    study = [
        walk_stats(Walk("p", *read_study_pickle(f), None, "study"))
        for f in sorted((DATA / "paper_study_dev" / "nocoffee").glob("*_positions.pkl"))
    ]
    # straightness of a goal-directed walk: recorded 0.977 (pilot), 0.91-0.99 (the paper study's
    # straight walks, median 0.934); generated within that range
    assert diag["straightness"] > 0.95
    rec = np.array([r["straightness"] for r in study])
    assert 0.90 < rec.min() and np.median(rec) < 0.95
    straight_gen = np.array([g["straightness"] for g in gen])
    assert np.all((straight_gen > 0.9) & (straight_gen <= 1.0))
    assert rec.min() < np.median(straight_gen) < rec.max()
    # sway (RMS from the walk's own 1 s average): the pilot hat 0.6-1.3 cm, the paper study's
    # walkers 0.7-3.4 cm (median 1.4); generated walkers in the same range
    assert 0.004 < diag["sway_rms_m"] < 0.015 and 0.004 < right["sway_rms_m"] < 0.015
    rec_sway = np.array([r["sway_rms_m"] for r in study])
    assert 0.005 < rec_sway.min() and rec_sway.max() < 0.04
    sway = np.array([g["sway_rms_m"] for g in gen])
    assert 0.005 < sway.min() and sway.max() < 0.04
    assert 0.5 * np.median(rec_sway) < np.median(sway) < 2.0 * np.median(rec_sway)
    # the one pilot walker is faster than the stated indoor band; generated walkers follow the band
    assert diag["trip_speed_mps"] > 0.6
    assert np.median([g["trip_speed_mps"] for g in gen]) < diag["trip_speed_mps"]


def test_generate_from_a_scenario():
    from companion.scenario import load_scenario

    sc = load_scenario("paper-obstacle")  # an unknown 0.5 m square spill at (0.7, 0.8)
    (ob,) = sc.obstacles
    for w in walkers("detour", 8, seed0=3, scenario=sc):
        dev = np.abs(_lateral_m(w.xy_m, START, GOAL)).max()
        assert 0.7 <= dev <= 1.5
        inside_x = (w.xy_m[:, 0] > ob.x_m[0] - 0.2) & (w.xy_m[:, 0] < ob.x_m[1] + 0.2)
        inside_y = (w.xy_m[:, 1] > ob.y_m[0] - 0.2) & (w.xy_m[:, 1] < ob.y_m[1] + 0.2)
        assert not np.any(inside_x & inside_y), "keeps 0.2 m off the spill's edges"
    tri = generate("triangle", load_scenario("paper-triangle"), seed=0)
    assert np.linalg.norm(tri.xy_m - GOAL_B, axis=1).min() < 0.01
    # an explicit keyword wins over the scenario
    w = generate("straight", sc, seed=0, goal_m=(0.0, 2.0))
    assert np.linalg.norm(w.xy_m[-1] - (0.0, 2.0)) < 0.01
