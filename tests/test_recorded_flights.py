"""Closed-loop lockstep flights against recorded people, with the defaults: each flight here once
entered the keep-out square, and the test keeps the mechanism found fixed (docs/recorded.md)."""

from __future__ import annotations

from pathlib import Path

import pytest

from companion.scenario import load_scenario
from tools.evaluate import run_one
from tools.walkio import load_walk


def _fly(shared_data: Path, rel: str, method: str = "infer") -> dict:
    walk = load_walk(shared_data / "paper_study_dev" / rel)
    return run_one(load_scenario("paper-room"), walk, method)


@pytest.mark.slow
def test_stepping_round_the_spill_is_tracked_and_flown_round(shared_data: Path) -> None:
    """p1, coffee: she turns north round the spill at 0.8 m/s.  The first version's tracker
    refused 7 samples of the turn (its prediction ran on west), restarted the track, and the
    drone, dodging the restarted track's ghost, met her head-on: 275 control steps inside."""
    res = _fly(shared_data, "coffee/p1_coffee_irrational_positions.pkl")
    assert res["poses"].get("gated", 0) == 0 and res["poses"].get("reinit", 0) == 0
    assert res["violations"] == 0
    assert res["min_distance_m"] > 0.3  # the keep-out square's half-diagonal is 0.21 m
    assert res["reached_goal"] and res["travel_time_s"] < 20.0
