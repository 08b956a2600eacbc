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
    assert res["reached_goal"] and res["travel_time_s"] < 25.0  # the paper's drone: 15.8 s logged


def test_human_model_flag_chooses_the_paper_model_or_ours() -> None:
    import argparse

    from tools.eval_cli import add_arguments, predictor_settings

    p = argparse.ArgumentParser()
    add_arguments(p)
    ours = predictor_settings(p.parse_args([]))  # the defaults
    assert ours.heading_goal is True and ours.standing_is_evidence is False and ours.places == 2
    paper = predictor_settings(p.parse_args(["--human-model", "paper"]))
    assert paper.heading_goal is False and paper.standing_is_evidence is True
    assert paper.places == 0  # the paper's goal set: the known goals only
    with pytest.raises(SystemExit):
        p.parse_args(["--human-model", "oracle"])


@pytest.mark.slow
def test_a_study_of_the_paper_runs_reports_the_paper_drone_beside_ours(
    shared_data: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import json

    from tools.cli import main as wary_main

    src = shared_data / "paper_study_dev" / "nocoffee"
    out = tmp_path / "study"
    # a directory of the study holds metrics.txt files beside the pickles: they are not walks
    code = wary_main(
        ["eval", "--scenario", "paper-room", "--walks", str(src / "p0_nocoffee_a*"),
         "--methods", "infer", "--workers", "1", "--quiet", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    rows = json.loads((out / "metrics.json").read_text())
    assert [r["walk"] for r in rows] == ["p0_nocoffee_adaptive_positions.pkl"]
    r = rows[0]
    assert r["paper_min_distance_m"] == pytest.approx(0.8809, abs=1e-3)  # its metrics.txt
    assert 10.0 < r["paper_flight_s"] < 13.0 and r["paper_travel_time_s"] > r["paper_flight_s"]
    assert r["violations"] == 0 and r["reached_goal"]
    report = (out / "report.md").read_text()
    line = next(ln for ln in report.splitlines() if ln.startswith("| p0_nocoffee_adaptive |"))
    assert "0.88, 13.7" in line
