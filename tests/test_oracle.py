"""The oracle forecast (tools/oracle.py, ``wary eval --oracle``): her true cells step by step, the
decomposition ``oracle:H`` (model + truth over H s), bad input, and closed-loop flights in which
a perfect forecast keeps clear where the companion's own forecast did not."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from companion.errors import InputError
from companion.grid import Grid
from companion.pipeline import PipelineSettings
from companion.planner import PAPER_ROOM
from companion.scenario import load_scenario
from tools.evaluate import EvalSettings
from tools.montecarlo_eval import replay
from tools.oracle import oracle_occupancy, parse_forecast


def _walking_east(t_s: float) -> np.ndarray:
    return np.array([-1.013 + 0.5 * t_s, 0.812])  # 0.5 m/s east, off the cell edges


def test_oracle_forecast_is_one_at_her_true_cell_at_every_step() -> None:
    grid = Grid.over_room(PAPER_ROOM, 0.05)
    occ = oracle_occupancy(_walking_east, grid, 0.5, 0.1, 40)
    assert occ.n_steps == 40 and occ.dt_s == 0.1 and occ.t0_s == 0.5
    for k in range(41):
        x_m, y_m = _walking_east(0.5 + 0.1 * k)
        g = occ.grid_at(k)
        assert occ.total_mass(k) == pytest.approx(1.0)
        iy, ix = np.unravel_index(int(np.argmax(g)), g.shape)
        # the lit cell contains her: a rectangle round her has mass 1, one 6 cm off has none
        assert grid.x0_m + ix * 0.05 <= x_m < grid.x0_m + (ix + 1) * 0.05
        assert grid.y0_m + iy * 0.05 <= y_m < grid.y0_m + (iy + 1) * 0.05
        assert occ.rect_mass(k, x_m - 0.01, x_m + 0.01, y_m - 0.01, y_m + 0.01) == 1.0
        assert occ.rect_mass(k, x_m + 0.06, x_m + 0.2, y_m - 0.01, y_m + 0.01) == 0.0
    # a horizon of 1 s: steps after it are empty
    cut = oracle_occupancy(_walking_east, grid, 0.5, 0.1, 40, horizon_s=1.0)
    assert [round(cut.total_mass(k)) for k in (0, 10, 11, 40)] == [1, 1, 0, 0]


def test_oracle_refuses_a_truth_outside_the_grid_and_bad_specs() -> None:
    grid = Grid.over_room(PAPER_ROOM, 0.05)
    with pytest.raises(ValueError, match=r"\(4\.500, 0\.800\) m at t = 0\.50 s is outside"):
        oracle_occupancy(lambda t: np.array([9.0 * t, 0.8]), grid, 0.0, 0.5, 4)
    with pytest.raises(ValueError, match="dt_s must be positive"):
        oracle_occupancy(_walking_east, grid, 0.0, 0.0, 4)
    assert parse_forecast("model") is None and parse_forecast("oracle") == math.inf
    assert parse_forecast("oracle:1.5") == 1.5
    for bad in ("oracle:", "oracle:-1", "oracle:nan", "oracle:inf", "truth", "oracle:x"):
        with pytest.raises(ValueError, match="forecast must be model, oracle or oracle:H"):
            parse_forecast(bad)
    with pytest.raises(InputError, match="got 'psychic'"):
        EvalSettings(forecast="psychic")


@pytest.mark.slow
def test_a_flight_the_model_loses_is_clean_with_her_true_future() -> None:
    """Trial 35 of seed 0 with the paper's system (``PipelineSettings.paper()``, the companion's
    defaults): it enters her keep-out (a Monte-Carlo violator with the issue-13 walkers); with
    her true 4 s future as its forecast the same robot, planner and certificate keep clear.  The
    decomposition: her truth over the first 1 s on top of the model is already enough here (the
    model's first second is what it gets wrong), and so is 2 s.
    Measured: 30 violating steps, min 0.120 m with the model; 0 and 0.338 m with the oracle;
    oracle:1 0 and 0.228 m; oracle:2 0 and 0.426 m.  (With the old walkers this was trial 43,
    where oracle:1 still violated: 58 steps, 0.048 m; the walks of every trial changed.)"""
    from companion.settings import PredictorSettings

    base = load_scenario("paper-room")
    # the model's forecast alone, without the places she stood at (with them this flight is
    # clean)
    paper = PipelineSettings(nearfield_horizon_s=0.0, predictor=PredictorSettings(places=0))
    runs = {
        f: replay(0, 35, base, record=False, settings=EvalSettings(pipeline=paper, forecast=f))
        for f in ("model", "oracle", "oracle:1", "oracle:2")
    }
    model, oracle = runs["model"], runs["oracle"]
    assert model["violations"] > 0 and model["min_distance_m"] < 0.15
    assert oracle["violations"] == 0 and oracle["reached_goal"]
    assert oracle["min_distance_m"] > 0.15 + 0.1  # l/2 and more than a tracking box clear
    assert runs["oracle:1"]["violations"] == 0  # a perfect first second is enough here
    assert runs["oracle:2"]["violations"] == 0


def test_monte_carlo_cli_flies_the_oracle_and_says_it_is_a_floor(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from tools.cli import main as wary_main

    out = tmp_path / "mc.json"
    code = wary_main(["eval", "--monte-carlo", "2", "--oracle", "--workers", "1",
                      "--json", str(out)])  # fmt: skip
    printed = capsys.readouterr().out
    assert "forecast oracle: her true future was given to the planner" in printed
    d = json.loads(out.read_text())
    assert d["companion"]["forecast"] == "oracle" and d["runs"] == 2
    assert d["violation_runs"] == 0 and d["tracking_escapes"] == 0
    assert all(r["sim_s"] > 3.0 and r["plans"] > 5 for r in d["rows"])  # real flights
    assert code == 1  # 2 runs cannot show 1 %: the exit status is the claim's, as without it
