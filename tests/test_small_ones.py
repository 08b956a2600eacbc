"""Issue 17's small ones: the demo's work directory (said and kept or deleted), a negative
``--start`` without ``=``, and the predict plot's forecast times (apart) and heading goal (in the
legend).  The mock mocap's pacing and the NatNet error are in tests/test_bridge.py."""

from __future__ import annotations

import argparse
import io
import itertools

import pytest
from matplotlib.text import Text

from companion.predictor import Predictor
from companion.scenario import load_scenario
from companion.settings import PredictorSettings
from sitl.factory import parse_vec3
from tests.netutil import free_port
from tools.cli import main
from tools.demo import add_arguments as demo_arguments
from tools.predict_cli import replay
from tools.replay import load_walk_spec, resample


def test_demo_temporary_work_dir_is_said_temporary_and_deleted():
    from tools.demo import demo_work_dir

    out = io.StringIO()
    with demo_work_dir(None, False, out) as work:
        (work / "flight.mcap").write_bytes(b"x")
        assert work.is_dir()
    assert not work.exists()
    lines = out.getvalue().splitlines()
    assert lines == [
        f"wary demo: work dir {work} (temporary, deleted at the end; --keep or --work-dir DIR "
        "keeps it)",
        f"wary demo: deleted the temporary work dir {work}",
    ]


def test_demo_keeps_its_work_dir_when_asked_and_says_where_the_log_is(tmp_path):
    from tools.demo import demo_work_dir

    out = io.StringIO()
    with demo_work_dir(None, True, out) as work:
        (work / "flight.mcap").write_bytes(b"x")
    try:
        assert (work / "flight.mcap").read_bytes() == b"x"
        assert out.getvalue().splitlines()[-1] == (
            f"wary demo: flight log {work / 'flight.mcap'} (work dir {work} kept)"
        )
    finally:
        (work / "flight.mcap").unlink()
        work.rmdir()
    out = io.StringIO()
    with demo_work_dir(str(tmp_path / "w"), False, out) as work:
        (work / "walk.csv").write_text("t,x,y\n")
    assert (tmp_path / "w" / "walk.csv").exists()
    assert out.getvalue().splitlines()[0] == f"wary demo: work dir {tmp_path / 'w'} (kept)"
    p = argparse.ArgumentParser()
    demo_arguments(p)
    assert p.parse_args(["--keep"]).keep and not p.parse_args([]).keep


def test_negative_number_lists_need_no_equals_sign():
    from tools.cli import join_negative_values

    p = argparse.ArgumentParser()
    p.add_argument("--start")
    p.add_argument("--dt", type=float)
    p.add_argument("--quiet", action="store_true")
    argv = ["--start", "-1,2,0", "--dt", "-.5", "--quiet", "--", "--start", "-1"]
    assert join_negative_values(p, argv) == ["--start=-1,2,0", "--dt=-.5", "--quiet", "--",
                                             "--start", "-1"]  # fmt: skip
    # an option after it stays an option; a store_true flag takes no value
    assert join_negative_values(p, ["--start", "-h"]) == ["--start", "-h"]
    assert join_negative_values(p, ["--quiet", "-1,2"]) == ["--quiet", "-1,2"]
    assert parse_vec3(p.parse_args(join_negative_values(p, argv[:2])).start, "--start") == (
        -1.0, 2.0, 0.0)  # fmt: skip


@pytest.mark.network
def test_sitl_starts_at_a_negative_start_given_without_equals(capsys):
    argv = ["sitl", "--start", "-1,2,0", "--geofence", "-2,1.66,-1.04,2.62,0,2.5"]
    argv += ["--duration", "0.1", "--mavlink", f"udpout:127.0.0.1:{free_port()}"]
    assert main(argv) == 0
    assert "wary sitl: stopped at t=0.10s" in capsys.readouterr().out


@pytest.fixture(scope="module")
def predict_report():
    scenario = load_scenario("paper-room")
    walk = load_walk_spec("generate:straight", scenario, seed=0)
    settings = PredictorSettings.paper()
    t_s, xy_m = resample(walk, settings.dt_s)
    rep = replay(Predictor(settings, scenario.room, scenario.goals_m), t_s, xy_m, keep_every=4)
    return rep, xy_m, scenario


def test_predict_plot_forecast_times_do_not_overlap_and_heading_goal_is_explained(
    predict_report,
):
    from tools.predict_cli import HEADING_GOAL_NOTE, report_figure

    rep, xy_m, scenario = predict_report
    assert "heading" in rep["goal_labels"]
    fig = report_figure(rep, xy_m, scenario)
    fig.canvas.draw()
    renderer = fig.canvas.get_renderer()
    texts = [t for t in fig.findobj(Text) if t.get_visible() and t.get_text()]
    times = [t for t in texts if "t=" in t.get_text()]
    assert len(times) == 3, [t.get_text() for t in times]
    boxes = [t.get_window_extent(renderer) for t in times]
    for a, b in itertools.combinations(boxes, 2):
        assert not a.overlaps(b), (a, b)
    legend = fig.axes[0].get_legend()
    labels = [t.get_text() for t in legend.get_texts()]
    assert HEADING_GOAL_NOTE in labels and "known goals" in labels
    assert HEADING_GOAL_NOTE.startswith('goal "heading"')
