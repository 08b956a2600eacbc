"""The generated walkers against the recorded people (issue 13, item 6; docs/walkers.md).

Statistics from tools/walkstats.py, the same code for both.  The paper study's own walks (the
paper's room, start and goal) are compared with ``tools.walkgen`` walkers on the same start and
goal: ``straight`` with ``nocoffee``, ``detour`` with ``coffee``.  Each band is a number: the
generated median across walkers must lie within the stated fraction of the recorded median.
The Monte-Carlo trials themselves (random legs in the room) are checked for the two things that
do not depend on the leg: sway-driven heading rate and how steeply a detour leaves its line.

About 15 s (48 generated walks, 28 recorded ones).
"""

from __future__ import annotations

import numpy as np
import pytest

from tools.walkstats import WalkStatistics, summarise, walk_statistics
from tools.walkstats_cli import DEFAULT_DATA, read_study_pickle

pytestmark = pytest.mark.skipif(
    not (DEFAULT_DATA / "paper_study_dev").is_dir(), reason=f"no recorded walks at {DEFAULT_DATA}"
)

#: statistic -> allowed |generated median / recorded median - 1|, per comparison.
BANDS: dict[tuple[str, str], dict[str, float]] = {
    ("straight", "nocoffee"): {
        "speed_median_mps": 0.20,
        "speed_cv": 0.30,
        "heading_rate_median_dps": 0.30,
        "max_lateral_m": 0.35,
        "max_lateral_frac": 0.35,
        "max_lateral_speed_mps": 0.35,
        "departure_ratio": 0.35,
    },
    ("detour", "coffee"): {
        "speed_median_mps": 0.20,
        "speed_cv": 0.30,
        "heading_rate_median_dps": 0.30,
        "max_lateral_m": 0.25,
        "max_lateral_frac": 0.25,
        "max_lateral_speed_mps": 0.30,
        "departure_ratio": 0.20,
    },
}


def _recorded(cond: str) -> list[WalkStatistics]:
    files = sorted((DEFAULT_DATA / "paper_study_dev" / cond).glob("*_positions.pkl"))
    return [walk_statistics(*read_study_pickle(f)) for f in files]


@pytest.fixture(scope="module")
def generated() -> dict[str, list[WalkStatistics]]:
    from tools.walkgen import walkers

    return {
        kind: [walk_statistics(w.t_s, w.xy_m) for w in walkers(kind, 24, seed0=0)]
        for kind in ("straight", "detour")
    }


@pytest.mark.parametrize("kind, cond", list(BANDS))
def test_generated_walkers_land_in_the_recorded_bands(kind, cond, generated) -> None:  # type: ignore[no-untyped-def]
    rec = summarise(_recorded(cond))
    gen = summarise(generated[kind])
    bad = []
    for name, tol in BANDS[(kind, cond)].items():
        r, g = rec[name][0], gen[name][0]
        if not abs(g / r - 1.0) <= tol:
            bad.append(f"{name}: generated {g:.3f}, recorded {cond} {r:.3f} (band +-{tol:.0%})")
    assert not bad, "; ".join(bad)
    # neither stops in the middle nor turns back on the way (medians: 0 for both)
    for name in ("stopped_frac", "turn_backs"):
        assert rec[name][0] == 0.0 and gen[name][0] == 0.0, name


def test_the_old_walkers_would_have_failed() -> None:
    """The bands discriminate: the pre-issue-13 straight walkers (sway 0.8-2 cm at 0.7-0.95 Hz,
    wander 2.5-5 cm) measured 4 deg/s heading rate and 0.06 m max lateral (docs/walkers.md),
    outside +-30 % of the recorded 21 deg/s and +-35 % of 0.17 m."""
    rec = summarise(_recorded("nocoffee"))
    assert abs(4.0 / rec["heading_rate_median_dps"][0] - 1.0) > 0.3
    assert abs(0.06 / rec["max_lateral_m"][0] - 1.0) > 0.35


def test_monte_carlo_walkers_sway_and_leave_their_line_like_people() -> None:
    """The walks ``wary eval --monte-carlo`` flies (trials 0-39 of seed 0 in paper-room)."""
    from tools.walkstats_cli import montecarlo_tracks

    mc = montecarlo_tracks(40, seed=0)
    by_kind: dict[str, list[WalkStatistics]] = {}
    for kind, (t, xy) in mc:
        by_kind.setdefault(kind, []).append(walk_statistics(t, xy))
    nocoffee, coffee = summarise(_recorded("nocoffee")), summarise(_recorded("coffee"))
    # heading rate on a straight leg: inside the recorded indoor range +-25 %, from the pilot
    # walker (0.6 m/s, 10 deg/s) to the paper study's (0.45 m/s, 21 deg/s).  The Monte-Carlo
    # speeds are uniform in 0.3-0.7 m/s and a faster walker's sway turns her heading less; the
    # old walkers measured 6 deg/s here
    from tools.walkio import load_walks

    bags = sorted((DEFAULT_DATA / "pilot_walks_same_room").glob("*.bag"))
    pilot = summarise([walk_statistics(w.t_s, w.xy_m) for b in bags for w in load_walks(b)])
    lo = 0.75 * min(pilot["heading_rate_median_dps"][0], nocoffee["heading_rate_median_dps"][0])
    hi = 1.25 * max(pilot["heading_rate_median_dps"][0], nocoffee["heading_rate_median_dps"][0])
    hr = summarise(by_kind["straight"])["heading_rate_median_dps"][0]
    assert lo < hr < hi, (lo, hr, hi)
    # a detour leaves its line no more steeply than the coffee walkers (+25 %)
    dr = summarise(by_kind["detour"])["departure_ratio"][0]
    assert dr < 1.25 * coffee["departure_ratio"][0], dr
    # nobody crawls: every walker walks at 0.2 m/s or more while moving
    speeds = np.array([s.speed_median_mps for v in by_kind.values() for s in v])
    assert np.all(speeds > 0.2), speeds.min()
