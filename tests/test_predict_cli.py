import json

import numpy as np
import pytest

from tools.cli import main


def _csv(tmp_path, text, name="walk.csv"):
    p = tmp_path / name
    p.write_text(text)
    return str(p)


def _straight_csv(tmp_path):
    t = np.arange(0, 6, 0.05)
    start, goal = np.array([1.2, -0.8]), np.array([-0.17, 2.60])  # towards the paper's goal
    d = (goal - start) / np.linalg.norm(goal - start)
    x = start[0] + 0.45 * t * d[0]
    y = start[1] + 0.45 * t * d[1]
    rows = "\n".join(f"{a:.3f},{b:.4f},{c:.4f}" for a, b, c in zip(t, x, y, strict=True))
    return _csv(tmp_path, "t,x,y\n" + rows + "\n")


def test_predict_writes_the_report(tmp_path, capsys):
    out = tmp_path / "r.json"
    png = tmp_path / "r.png"
    rc = main(
        ["predict", "--walk", _straight_csv(tmp_path), "--json", str(out), "--plot", str(png),
         "--quiet", "--horizon", "2", "--cell", "0.1"]
    )  # fmt: skip
    assert rc == 0
    rep = json.loads(out.read_text())
    n = len(rep["t"])
    assert n > 50
    for key in ("beta_posterior", "mean_log_beta", "goal_posterior", "loglik_1s"):
        assert len(rep[key]) == n
    assert len(rep["beta_values"]) == 10 and len(rep["goals"]) == 1
    assert np.allclose(np.sum(rep["beta_posterior"], axis=1), 1.0)
    # a person walking straight at the known goal: confidence ends high, forecasts explain her
    assert rep["mean_log_beta"][-1] > 1.5
    ll = [v for v in rep["loglik_1s"] if v is not None]
    assert np.median(ll) > 0.0  # density above 1 per m^2 at her true position 1 s later
    assert png.stat().st_size > 10_000


@pytest.mark.parametrize(
    "content, needle",
    [
        ("", "empty"),
        ("t,x,y\n0,0,0\n0.1,nan,0\n0.2,0.1,0\n", "nan"),
        ("t,x,y\n0,0,0\n0.2,0.1,0\n0.1,0.2,0\n", "time"),
        ("a,b,c\n1,2,3\n", "t"),
    ],
)
def test_garbage_walks_give_one_clear_line(tmp_path, capsys, content, needle):
    rc = main(["predict", "--walk", _csv(tmp_path, content), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc != 0
    assert len(err.splitlines()) == 1 and err.startswith("wary predict: error:")
    assert needle.lower() in err.lower()
    assert "Traceback" not in err


def test_bag_without_the_topic(shared_data, capsys):
    bag = shared_data / "pilot_walks_same_room" / "sylvia_diagonal.bag"
    rc = main(["predict", "--walk", str(bag), "--topic", "/no/such/topic", "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and len(err.splitlines()) == 1 and "/vicon/hat/hat" in err


def test_scenario_with_a_missing_key(tmp_path, capsys):
    sc = tmp_path / "s.toml"
    sc.write_text("[room]\nx_m = [-2, 2]\ny_m = [-2, 2]\n[robot]\nstart=[0,0,1]\ngoal=[1,1,1]\n")
    rc = main(["predict", "--walk", _straight_csv(tmp_path), "--scenario", str(sc), "--quiet"])
    err = capsys.readouterr().err.strip()
    assert rc == 2 and "missing key 'human'" in err and len(err.splitlines()) == 1


def test_bad_flags(tmp_path, capsys):
    rc = main(["predict", "--walk", _straight_csv(tmp_path), "--dt", "-1", "--quiet"])
    assert rc == 2 and "--dt" in capsys.readouterr().err
    with pytest.raises(SystemExit) as e:
        main(["predict", "--walk", "x.csv", "--dt", "fast"])
    assert e.value.code == 2


def test_walk_outside_the_room(tmp_path, capsys):
    p = _csv(tmp_path, "t,x,y\n0,5,5\n0.1,5.1,5\n0.2,5.2,5\n")
    rc = main(["predict", "--walk", p, "--quiet"])
    assert rc == 2 and "outside the room" in capsys.readouterr().err


def test_help_lists_subcommands(capsys):
    from tools.cli import _available

    with pytest.raises(SystemExit):
        main(["--help"])
    out = capsys.readouterr().out
    assert "predict" in _available()
    for name in _available():
        assert name in out
        with pytest.raises(SystemExit) as e:  # each has its own --help
            main([name, "--help"])
        assert e.value.code == 0


@pytest.mark.parametrize(
    "rel, scenario",
    [
        ("eth_ucy/seq_eth/obsmat.txt", "eth"),
        ("eth_ucy/seq_hotel/obsmat.txt", "hotel"),
        ("eth_ucy/ucy_and_hotel_2p5hz/crowds_zara01.txt", "zara"),
        ("eth_ucy/ucy_and_hotel_2p5hz/students003.txt", "univ"),
        ("thor/exp-1-run-2.csv", "thor"),
    ],
)
@pytest.mark.slow
def test_predict_reads_every_published_format(shared_data, tmp_path, rel, scenario):
    out = tmp_path / "r.json"
    rc = main(["predict", "--walk", str(shared_data / rel), "--scenario", scenario,
               "--horizon", "1.5", "--json", str(out), "--quiet"])  # fmt: skip
    assert rc == 0
    rep = json.loads(out.read_text())
    n = len(rep["t"])
    assert n > 20 and len(rep["beta_posterior"]) == n
    assert np.allclose(np.sum(rep["goal_posterior"], axis=1), 1.0)
    assert len(rep["goal_labels"]) == len(rep["goals"]) + 2  # known goals, heading, places
    assert all(len(row) == len(rep["goal_labels"]) for row in rep["goal_posterior"])
    # the forecast explains these real walkers at least somewhat: finite 1 s log-likelihoods
    ll = [v for v in rep["loglik_1s"] if v is not None]
    assert ll and all(np.isfinite(ll))
