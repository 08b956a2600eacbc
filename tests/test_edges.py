"""The edges (issue 13, item 4): a person at or past the room's edge, leaving and re-entering the
grid, standing still for a minute, or faster than the model allows; and the warm-up that leaves
no compile or stencil build to the flight.

The paper room is x in [-2.0, 1.66], y in [-1.04, 2.62]; its 5 cm grid has 74 x 74 cells and ends
at x = 1.70, y = 2.66 (docs/predict.md, "Edges").
"""

from __future__ import annotations

import json
import math
import subprocess
import sys
from collections.abc import Callable
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from companion.errors import InputError
from companion.grid import Grid
from companion.nearfield import nearfield_grids
from companion.occupancy import Occupancy
from companion.pipeline import Pipeline, PipelineSettings, lost_person_occupancy
from companion.planner import PAPER_ROOM
from companion.predictor import Predictor
from companion.scenario import load_scenario
from companion.settings import PredictorSettings
from companion.warmup import warm_up
from tools.cli import main
from tools.oracle import oracle_occupancy
from tools.replay import check_in_room
from tools.study import write_report
from tools.walkio import Walk

REPO = Path(__file__).resolve().parents[1]
GRID = Grid.over_room(PAPER_ROOM, 0.05)
BOUND_M = np.array([0.146, 0.146, 0.072])  # the shipped certificate's


def _path(
    pts: list[tuple[float, float]], speed_mps: float, dt_s: float = 0.05, stand_s: float = 0.0
):  # type: ignore[no-untyped-def]
    """(t, xy) of a walk through ``pts`` at ``speed_mps``, then standing ``stand_s`` with 0.3 mm
    jitter (a real mocap stream of a standing person)."""
    t, xy = [0.0], [np.asarray(pts[0], dtype=np.float64)]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        a_, b_ = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
        n = max(1, math.ceil(np.linalg.norm(b_ - a_) / speed_mps / dt_s))
        for i in range(1, n + 1):
            t.append(t[-1] + np.linalg.norm(b_ - a_) / speed_mps / n)
            xy.append(a_ + (b_ - a_) * i / n)
    rng = np.random.default_rng(0)
    for _ in range(round(stand_s / dt_s)):
        t.append(t[-1] + dt_s)
        xy.append(xy[-1] + rng.normal(0.0, 3e-4, 2))
    return np.asarray(t), np.asarray(xy)


def _csv(path: Path, t: np.ndarray, xy: np.ndarray) -> str:
    rows = "\n".join(f"{a:.4f},{p[0]:.5f},{p[1]:.5f}" for a, p in zip(t, xy, strict=True))
    path.write_text("t,x,y\n" + rows + "\n")
    return str(path)


EDGE_WALKS = {  # all from (0, 0.5) at 0.47 m/s
    "4 cm past the grid's edge": [(0.0, 0.5), (1.74, 0.5)],
    "at the grid's edge": [(0.0, 0.5), (1.70, 0.5)],
    "at the room's edge": [(0.0, 0.5), (1.66, 0.5)],
    "24 cm outside the room": [(0.0, 0.5), (1.90, 0.5)],
    "out past the grid and back in": [(0.0, 0.5), (1.80, 0.5), (1.80, 1.0), (0.5, 1.0)],
    "past a corner": [(0.0, 0.5), (1.72, 2.70)],
}


def _past_grid_m(x: float, y: float) -> float:
    return max(GRID.x0_m - x, x - GRID.x_max_m, GRID.y0_m - y, y - GRID.y_max_m)


# -- wary predict ---------------------------------------------------------------------------------


@pytest.mark.parametrize("name", list(EDGE_WALKS))
def test_predict_a_walk_at_or_past_the_edge(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], name: str
) -> None:
    """Before: a walk ending past the grid's edge died with "zero-size array to reduction
    operation maximum" (the 1 s look-up of her density got an empty cell range).  Now it runs,
    warns, and the density where she really is 1 s later is read at the nearest edge cell, where
    the forecast holds her: walking straight out, it is not the 1e-12 floor."""
    t, xy = _path(EDGE_WALKS[name], 0.47)
    out = tmp_path / "r.json"
    rc = main(["predict", "--walk", _csv(tmp_path / "w.csv", t, xy), "--quiet", "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    rep = json.loads(out.read_text())
    ll = rep["loglik_1s"]
    assert all(v is None or math.isfinite(v) for v in ll)
    floor = math.log(1e-12 / 0.05**2)
    ts = np.asarray(rep["t"])
    for i, v in enumerate(ll):
        if v is None:
            continue
        x1, y1 = np.interp(ts[i] + 1.0, t, xy[:, 0]), np.interp(ts[i] + 1.0, t, xy[:, 1])
        # 1 s later she is past the grid's edge, straight on (a turn there is a model miss)
        if _past_grid_m(x1, y1) > 0 and len(EDGE_WALKS[name]) == 2:
            assert v > floor + 5.0, (ts[i], x1, y1, v)
    outside = np.any((xy[:, 0] > PAPER_ROOM.x_max_m) | (xy[:, 1] > PAPER_ROOM.y_max_m))
    if outside:
        assert "WARNING tools.predict_cli:" in err and "accepted" in err
        assert "outside the room" in err
        assert rep["notes"] and "outside the room" in rep["notes"][0]
    else:
        assert "WARNING" not in err and rep["notes"] == []


def test_predict_refuses_a_walk_further_out_than_the_margin(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t, xy = _path([(0.0, 0.5), (1.95, 0.5)], 0.47)  # 29 cm past the wall: a wrong file or frame
    rc = main(["predict", "--walk", _csv(tmp_path / "w.csv", t, xy), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and "outside the room" in err and "at most 0.25 m" in err


def test_check_in_room_accepts_a_few_cm_out_with_a_warning_and_refuses_more() -> None:
    def walk(x_end: float) -> Walk:
        t, xy = _path([(0.0, 0.5), (x_end, 0.5)], 0.47)
        return Walk(person_id="p", t_s=t, xy_m=xy, z_m=None, source="test")

    assert check_in_room(walk(1.60), PAPER_ROOM) is None
    w = check_in_room(walk(1.74), PAPER_ROOM)
    assert w is not None and "at most 8 cm out" in w and "accepted" in w
    with pytest.raises(InputError, match="outside the room"):
        check_in_room(walk(1.95), PAPER_ROOM)
    w = check_in_room(walk(1.70), PAPER_ROOM)  # at the grid's edge: 4 cm past the wall
    assert w is not None and "at most 4 cm out" in w


# -- the forecast's edge: occupancy, near-field, lost person, oracle ------------------------------


def test_her_mass_is_counted_where_she_stands_past_the_grid() -> None:
    """A person 4 cm past the grid's edge: the forecast holds her in the edge cells, and a
    rectangle round where she really stands - wholly off the grid - is answered by them (mass
    about 1; before: 0 plus the slack, she had vanished)."""
    pred = Predictor(PredictorSettings.paper(), PAPER_ROOM, [(-0.17, 2.60)])
    her = np.array([1.74, 0.5])
    for i in range(5):
        pred.observe(0.1 * i, her - np.array([0.047 * (4 - i), 0.0]))
    occ = pred.forecast(0.4, her)
    assert occ.total_mass(0) + occ.slack[0] == pytest.approx(1.0, abs=1e-6)
    # 2 cm either side of her in x (wholly past the grid), 6 cm in y (her bilinear split's rows)
    assert occ.rect_mass(0, 1.72, 1.76, 0.44, 0.56) > 0.99
    for k in range(1, occ.n_steps + 1):  # and stays there (she cannot walk through the wall)
        assert occ.rect_mass(k, 1.72, 1.76, -1.04, 2.62) > 0.0
    ix0, ix1, _, _ = occ.cell_range(1.72, 1.76, 0.44, 0.56)
    assert (ix0, ix1) == (GRID.nx - 1, GRID.nx)  # the edge column
    # a point on a cell boundary is one cell, a point below the grid the first one
    assert occ.cell_range(-1.5, -1.5, 0.0, 0.0)[:2] == (10, 11)
    assert occ.cell_range(-2.5, -2.4, -1.5, -1.4) == (0, 1, 0, 1)


@pytest.mark.parametrize(
    "args, match",
    [
        ((0, math.nan, 0.1, 0.0, 0.1), "finite"),
        ((0, 0.0, math.inf, 0.0, 0.1), "finite"),
        ((0, 0.2, 0.1, 0.0, 0.1), "min <= max"),
    ],
)
def test_rect_mass_refuses_bad_rectangles(args: tuple[float, ...], match: str) -> None:
    occ = Occupancy.from_grids(GRID, 0.0, 0.1, np.ones((2, GRID.ny, GRID.nx)) / GRID.cells)
    with pytest.raises(ValueError, match=match):
        occ.rect_mass(int(args[0]), *args[1:])


def test_nearfield_and_lost_discs_off_the_grid_are_never_empty() -> None:
    """Before: a near-field or lost-person disc whose centre is further off the grid than its
    radius marked no cell (a person 20 cm past the edge had no near-field at all).  Now the centre
    is projected onto the box of cell centres: every cell within r of the true centre is still
    marked (projection onto a convex set brings no point further), and the disc is never empty."""
    xc, yc = GRID.centers_m()
    rng = np.random.default_rng(3)
    for _ in range(50):
        p = np.array([rng.uniform(-3.0, 3.0), rng.uniform(-2.0, 3.5)])
        radii = np.array([0.06, 0.2, 0.5])
        occ = nearfield_grids(GRID, p, np.zeros(2), radii, 0.1)
        for k, r in enumerate(radii):
            assert occ[k].sum() >= 1
            inside = np.hypot(xc - p[0], yc - p[1]) <= r
            assert np.all(occ[k][inside] == 1.0)  # a superset of the true disc
    # 20 cm past the east edge: the near-field's first steps now mark the edge cells
    occ = nearfield_grids(GRID, np.array([1.90, 0.5]), np.zeros(2), np.array([0.06]), 0.1)
    assert occ[0, :, -1].sum() >= 1 and occ[0, :, :-2].sum() == 0
    lost = lost_person_occupancy(GRID, np.array([2.2, 0.5]), 0.0, 0.0, 0.1, 5, 1.5)
    assert lost.rect_mass(0, 1.6, 1.7, 0.4, 0.6) >= 1.0  # 50 cm out, seen just now


def test_oracle_holds_a_truth_past_the_edge_in_the_edge_cell() -> None:
    occ = oracle_occupancy(lambda t: np.array([1.74, 0.5]), GRID, 0.0, 0.1, 4)
    assert occ.total_mass(4) == 1.0 and occ.grid_at(4)[:, -1].sum() == 1.0
    with pytest.raises(ValueError, match="outside the forecast grid by more than 0.25 m"):
        oracle_occupancy(lambda t: np.array([2.0, 0.5]), GRID, 0.0, 0.1, 4)


# -- the pipeline (the daemon's core) -------------------------------------------------------------


def _fly(
    pipe: Pipeline,
    t: np.ndarray,
    xy: np.ndarray,
    t_end_s: float,
    on_replan: Callable[[float], None],
) -> None:
    """Feed the walk's samples as recorded and step the pipeline every 20 ms to ``t_end_s``."""
    i = 0
    for n in range(round(t_end_s / 0.02) + 1):
        now = n * 0.02
        while i < len(t) and t[i] <= now + 1e-9:
            pipe.on_pose("h0", float(t[i]), xy[i])
            i += 1
        n_fc = len(pipe.timings.forecast_ms)
        pipe.step(now)
        if len(pipe.timings.forecast_ms) > n_fc:
            on_replan(now)


def _pipeline(preset: str = "paper") -> Pipeline:
    sc = load_scenario("paper-room")
    return Pipeline(PipelineSettings.preset(preset), sc.room, sc.goals_m, BOUND_M,
                    sc.robot_start_m, sc.robot_goal_m)  # fmt: skip


@pytest.mark.parametrize("preset", ["paper", "cautious"])
def test_pipeline_person_out_past_the_grid_and_back_in(preset: str) -> None:
    """She walks 14 cm past the east wall (10 cm past the grid), along it, and back in, then
    stands.  No exception; at every replan while she is past the grid's edge her forecast mass is
    at the edge cells next to her (not lost); the core says so, and when she is back."""
    t, xy = _path(EDGE_WALKS["out past the grid and back in"], 0.47, stand_s=2.0)
    pipe = _pipeline(preset)
    outside = []

    def check(now: float) -> None:
        x, y = np.interp(now, t, xy[:, 0]), np.interp(now, t, xy[:, 1])
        occ = pipe.last_occupancy
        assert occ is not None
        if _past_grid_m(x, y) > 0.02:
            outside.append(now)
            m = occ.rect_mass(0, GRID.x_max_m - 0.05, GRID.x_max_m, y - 0.1, y + 0.1) - occ.slack[0]
            assert m > 0.99, (now, x, y, m)

    _fly(pipe, t, xy, float(t[-1]), check)
    assert len(outside) >= 5
    assert pipe.reactions["outside_room_episodes"] == 1
    assert pipe.reactions["outside_room_forecasts"] >= len(outside)
    texts = [text for _, text in pipe.notes]
    assert any("h0 is" in s and "outside the room" in s for s in texts)
    assert any("h0 back inside the room" in s for s in texts)
    assert pipe.reactions["lost_person_forecasts"] == 0


def test_pipeline_person_standing_still_a_minute() -> None:
    """60 s standing (0.3 mm mocap jitter): never lost, her forecast starts on her, every step's
    mass is accounted for (shown + slack = 1), the core says nothing."""
    t, xy = _path([(0.0, 0.5), (0.3, 0.5)], 0.47, stand_s=60.0)
    pipe = _pipeline()
    her = xy[-1]
    replans = []

    def check(now: float) -> None:
        occ = pipe.last_occupancy
        assert occ is not None
        replans.append(now)
        total = np.array([occ.total_mass(k) for k in range(occ.n_steps + 1)]) + occ.slack
        # the near-field's mass-1 disc adds to the forecast over its first second (union bound)
        after_nf = occ.dt_s * np.arange(occ.n_steps + 1) > pipe.settings.nearfield_horizon_s
        assert np.all(total >= 1.0 - 1e-4) and np.allclose(total[after_nf], 1.0, atol=1e-4)
        if now > 1.0:  # standing: her mass now is on her
            assert (
                occ.rect_mass(0, her[0] - 0.05, her[0] + 0.05, her[1] - 0.05, her[1] + 0.05) > 0.99
            )

    _fly(pipe, t, xy, float(t[-1]), check)
    assert len(replans) >= 300
    assert pipe.reactions["lost_person_forecasts"] == 0 and pipe.notes_total == 0
    assert pipe.pose_results.get("accepted", 0) >= 1200


def test_pipeline_person_standing_on_repeated_samples_is_forecast_by_reach() -> None:
    """The recorded pilot walks start with a second of bitwise-repeated samples (the logger
    re-sending a standing person's pose): the tracker takes no news from them, so a fresh track
    (velocity std 1 m/s) coasts and its position std grows about 1 m/s.  Before, the model was
    run from that ever wider start: 70-80 ms of CPU per forecast at 0.8-1 s (sylvia_right_angle,
    50 hypotheses), over the 50 ms budget.  Now, past ``wide_start_m`` (0.2 m) her forecast is
    the model's support at mass 1 (the circle round her 4-std start box, a cell a step at the
    forecast's speed) where she can have walked since her last fix at the lost speed: every
    such cell the model gives mass to is covered, none she cannot reach, the core says why, then
    she is lost."""
    sc = load_scenario("pilot-room")
    # the reach model alone: the near-field (added on top, round her estimate) is off here
    st = replace(PipelineSettings.paper(), nearfield_horizon_s=0.0)
    warm_up(st, sc.room, sc.goals_m, BOUND_M, sc.robot_start_m, sc.robot_goal_m)
    pipe = Pipeline(st, sc.room, sc.goals_m, BOUND_M, sc.robot_start_m, sc.robot_goal_m)
    her = np.array([-2.02, -1.048])
    t = np.arange(0.0, 1.6, 0.065)
    xy = np.repeat(her[None], t.size, axis=0)
    checked = []

    def check(now: float) -> None:
        p = pipe.persons["h0"]
        if not p.uncertain or p.tracker.lost(now):
            return
        occ = pipe.last_occupancy
        assert occ is not None
        est, cov = p.tracker.estimate(now)
        model = p.predictor.forecast(now, est, cov_m2=cov)  # on her own clock
        seen = p.tracker.last_accept_s
        assert seen is not None
        last_xy, _ = p.tracker.estimate(seen)
        reach = lost_person_occupancy(
            occ.grid, last_xy, now - seen, now, occ.dt_s, occ.n_steps, st.lost_speed_mps
        )  # fmt: skip
        for k in range(0, model.n_steps + 1, 5):
            j = min(occ.n_steps, math.floor(k * model.dt_s / occ.dt_s + 1e-9))  # not later
            disc, fc, can = occ.grid_at(j), model.grid_at(k), reach.grid_at(j) >= 1.0 - 1e-9
            # the model's support where she can have walked since her last fix, at mass 1
            assert np.all(disc[(fc > 0.0) & can] >= 1.0 - 1e-9), k
            assert np.all(disc[~can] <= 1e-9), k  # and nothing where she cannot be
        checked.append(now)

    _fly(pipe, t, xy, 1.6, check)
    assert len(checked) >= 3
    assert pipe.reactions["uncertain_episodes"] == 1 and pipe.reactions["lost_episodes"] == 1
    texts = [text for _, text in pipe.notes]
    assert "position is uncertain" in texts[0] and "lost" in texts[1]
    assert max(pipe.timings.forecast_cpu_ms) < 50.0  # the disc is cheap (the model was 70-80)


def test_pipeline_person_faster_than_the_model() -> None:
    """She runs at 3 m/s (the model's speed_max is 2 m/s, so its forecast walks at most 2.2 m/s
    and ends about a metre short of her 1 s later).  Before: the planner saw no mass where she
    would be.  Now: while she is faster than the model her forecast is every cell she can reach
    at her speed (mass 1 where she is 1 s later), on the default clock (her runner's speed
    estimate does not give the forecast 176 steps), and the core says so; after she stops, the
    sprint has not raised the model's walking-speed estimate."""
    t, xy = _path([(-1.8, -0.9), (1.5, 2.4)], 3.0, stand_s=3.0)
    pipe = _pipeline()
    hits = []

    def check(now: float) -> None:
        if not 0.2 <= now <= 0.5:  # mid-run (her filter has her speed), 1 s later still running
            return
        occ = pipe.last_occupancy
        assert occ is not None
        x1, y1 = np.interp(now + 1.0, t, xy[:, 0]), np.interp(now + 1.0, t, xy[:, 1])
        k = round(1.0 / occ.dt_s)
        hits.append(occ.rect_mass(k, x1 - 0.15, x1 + 0.15, y1 - 0.15, y1 + 0.15))
        steps.append(occ.n_steps)

    steps: list[int] = []
    _fly(pipe, t, xy, float(t[-1]), check)
    assert len(hits) >= 2 and min(hits) >= 1.0
    assert set(steps) == {pipe._pred_settings.n_steps}  # 40 steps of 0.1 s
    assert pipe.reactions["too_fast_episodes"] >= 1
    texts = [text for _, text in pipe.notes]
    assert any("faster than the model's speed_max 2 m/s" in s for s in texts)
    assert any("back within the model's speed" in s for s in texts)
    assert pipe.persons["h0"].predictor.speed.raw_mps < 1.0  # the prior 0.47 m/s and a little


# -- wary eval ------------------------------------------------------------------------------------


@pytest.mark.slow
def test_eval_flies_a_walk_past_the_edge(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    t, xy = _path(EDGE_WALKS["4 cm past the grid's edge"], 0.47)
    out = tmp_path / "run.json"
    rc = main(["eval", "--walk", _csv(tmp_path / "w.csv", t, xy), "--json", str(out)])
    err = capsys.readouterr().err
    assert rc == 0, err
    assert "WARNING tools.eval_cli:" in err and "INFO tools.eval_cli: note:" in err
    res = json.loads(out.read_text())
    assert res["violations"] == 0 and res["reached_goal"]
    assert res["reactions"]["outside_room_episodes"] == 1
    assert any("outside the room" in n for n in res["notes"])
    assert res["warmup_s"] >= 0.0 and res["forecast_max_ms"] > 0.0


def test_report_has_forecast_p99_and_max_per_flight(tmp_path: Path) -> None:
    base = {"env": "pilot-room", "min_distance_m": 0.4, "travel_time_s": 15.0, "reached_goal": True,
            "violations": 0, "fallbacks": 2, "sim_s": 20.0, "wall_s": 2.0, "forecast_p50_ms": 4.0,
            "plan_p50_ms": 1.0, "plan_max_ms": 9.0}  # fmt: skip
    results = [
        {**base, "walk": "a.bag", "method": "infer", "forecast_p99_ms": 31.25,
         "forecast_max_ms": 44.5, "forecast_cpu_max_ms": 20.04},
        {**base, "walk": "a.bag", "method": "fixed:10", "forecast_p99_ms": 12.0,
         "forecast_max_ms": 17.75},
    ]  # fmt: skip
    write_report(results, tmp_path, "wary eval test")
    report = (tmp_path / "report.md").read_text()
    assert "| walk | environment | method |" in report
    assert "| forecast p99 | forecast max | forecast max CPU |" in report
    row = "| a.bag | pilot-room | infer | 0.40 | 15.00 | 0 | 2 | 4.0 | 31.2 | 44.5 | 20.0 | 9.0 |"
    assert row in report
    assert "| a.bag | pilot-room | fixed:10 |" in report and "| 12.0 | 17.8 | - | 9.0 |" in report
    assert "forecast_max_ms: largest over flights 44.50" in report
    assert "forecast_cpu_max_ms: largest over flights 20.04" in report


# -- the warm-up ----------------------------------------------------------------------------------

_WARM_CHECK = r"""
import json, threading, multiprocessing as mp
import numpy as np
import companion.forecast as fc, companion.planner_kernel as pk, companion.predictor as pm
from companion.daemon_core import _worker
from companion.pipeline import Pipeline, PipelineSettings
from companion.scenario import load_scenario

def sigs():
    return {f"{m.__name__}.{k}": len(v.signatures) for m in (fc, pk)
            for k, v in vars(m).items() if hasattr(v, "signatures")}

sc = load_scenario("paper-room")
bound = np.array([0.146, 0.146, 0.072])
out = {}
for preset in ("paper", "cautious"):  # minimax and escape fallbacks, near-field off and on
    st = PipelineSettings.preset(preset)
    init = {"settings": st, "room": sc.room, "goals_m": np.asarray(sc.goals_m, dtype=float),
            "bound_m": bound, "start_enu_m": np.asarray(sc.robot_start_m, dtype=float),
            "warm_goal_enu_m": np.asarray(sc.robot_goal_m, dtype=float),
            "warm_person_xy_m": np.array([-0.17, 0.79])}  # (what the old warm-up wanted)
    conn, child = mp.Pipe()
    th = threading.Thread(target=_worker, args=(child, init), daemon=True)
    th.start()
    assert conn.poll(300.0) and conn.recv() == ("ready", None)
    conn.send(("exit",)); th.join(10.0)
    before, sets = sigs(), len(pm._SHARED_STENCILS)
    # a flight through the edges: she walks onto the robot's start and stands there (holding
    # fails: the min-risk motion), leaves past the east wall, comes back, runs, and is lost
    p = Pipeline(st, sc.room, sc.goals_m, bound, sc.robot_start_m, sc.robot_goal_m)
    kinds, builds = set(), 0
    path = [((0.6, 1.2), 0.0), ((-0.27, 2.24), 2.5), ((-0.27, 2.24), 6.0), ((1.78, 2.0), 10.5),
            ((1.0, 0.0), 15.0), ((-1.6, -0.8), 16.0), ((0.0, 0.0), 22.0)]
    ts = np.array([q[1] for q in path]); xs = np.array([q[0] for q in path])
    for n in range(int(19.0 / 0.02)):
        t = n * 0.02
        if t < 17.0 or t > 18.0:  # a second unseen: lost
            p.on_pose("h0", t, np.array([np.interp(t, ts, xs[:, 0]), np.interp(t, ts, xs[:, 1])])
                      + np.random.default_rng(n).normal(0, 3e-4, 2))
        if p.step(t):
            kinds.add(p.plan.kind)
        pred = p.persons["h0"].predictor
        builds += getattr(pred, "stencils_built", 0)
        pred.stencils_built = 0
    after = sigs()
    out[preset] = {"new": {k: after[k] - before[k] for k in after if after[k] != before[k]},
                   "fallbacks_loaded": [before["companion.planner_kernel.minimax_xy"],
                                        before["companion.planner_kernel.escape_xy"]],
                   "sets_ready": sets, "sets_after": len(pm._SHARED_STENCILS), "builds": builds,
                   "kinds": sorted(kinds), "reactions": p.reactions}
print(json.dumps(out))
"""


@pytest.mark.slow
def test_the_cores_warm_up_leaves_nothing_to_compile_or_build_in_flight() -> None:
    """In a fresh process: the daemon core's worker warms up and reports ready; then a flight
    through the edges (boxed in by her, so the min-risk fallback; out past the wall; a sprint;
    lost) compiles no numba kernel and builds no stencil set.  Before, the worker ran one forecast
    and one plan from a free start: the fallback kernels and all heading sets but one were left
    to the first replan that needed them (2.7-4 s on an empty numba cache)."""
    run = subprocess.run([sys.executable, "-c", _WARM_CHECK], cwd=REPO, capture_output=True,
                         text=True, timeout=900)  # fmt: skip
    assert run.returncode == 0, run.stderr[-3000:]
    res = json.loads(run.stdout.strip().splitlines()[-1])
    for preset, r in res.items():
        assert r["new"] == {}, (preset, r["new"])  # no kernel compiled in flight
        assert r["builds"] == 0 and r["sets_after"] == r["sets_ready"], preset
        assert min(r["fallbacks_loaded"]) >= 1, preset  # both fallback kernels ready at take-off
        assert r["sets_ready"] >= 33  # the goal's set and one per quantised heading (32)
        assert "min-risk" in r["kinds"], (preset, r["kinds"])  # the flight needed a fallback
        assert r["reactions"]["outside_room_episodes"] >= 1, preset
        assert r["reactions"]["lost_episodes"] >= 1, preset


def test_the_study_mocap_freezing_as_she_arrives_is_never_forecast_wider_than_lost(
    shared_data: Path,
) -> None:
    """p2_coffee_adaptive: 0.4 s after her last real pose (15.1 s; the logger then repeats it,
    the study's mocap froze as she arrived) her filtered position std is 26 cm (the agile
    filter's q t^3 / 3), past ``wide_start_m``, so she is forecast by reach.  Before, that reach
    was a 1.5 m disc round her at once (4 std and a cell, times sqrt 2), wider than the disc of
    a person lost for the same 0.4 s (0.6 m at 1.5 m/s), and it blocked the drone's goal 3 m
    away (a min-risk retreat, docs/recorded.md).  Now it is the intersection of the two: no
    cell she cannot have walked to since her last fix, at the lost speed."""
    from tools.walkio import drop_repeats, load_walk

    walk = drop_repeats(
        load_walk(shared_data / "paper_study_dev" / "coffee" / "p2_coffee_adaptive_positions.pkl")
    )
    sc = load_scenario("paper-room")
    st = replace(PipelineSettings.paper(), nearfield_horizon_s=0.0)  # the reach model alone
    pipe = Pipeline(st, sc.room, sc.goals_m, BOUND_M, sc.robot_start_m, sc.robot_goal_m)
    t, xy = walk.t_s - walk.t_s[0], walk.xy_m
    checked: list[float] = []

    def check(now: float) -> None:
        p = pipe.persons["h0"]
        if not p.uncertain or p.tracker.lost(now) or checked:
            return
        occ = pipe.last_occupancy
        seen = p.tracker.last_accept_s
        assert occ is not None and seen is not None
        last_xy, _ = p.tracker.estimate(seen)
        lost_r_m = st.lost_speed_mps * (now - seen) + GRID.cell_m  # the lost disc at step 0
        disc = occ.grid_at(0) >= 1.0 - 1e-9
        xc, yc = occ.grid.centers_m()
        far_m = float(np.hypot(xc - last_xy[0], yc - last_xy[1])[disc].max())
        assert 0.3 < far_m <= lost_r_m + 1e-9, (far_m, lost_r_m)  # was 1.5 m
        checked.append(now)

    _fly(pipe, t, xy, 16.0, check)
    assert checked and 15.3 < checked[0] < 15.8, checked  # her first uncertain forecast
